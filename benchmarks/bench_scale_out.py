"""Tiling and rendering on Dask against one process, byte identity, faults, and the scaling model (#28).

    python benchmarks/bench_scale_out.py          # 8192 px map (zooms 2-5, offsets 0 and 128), 1,000 renders
    python benchmarks/bench_scale_out.py --gta    # 24,576 px (GTA-UAV's size, zooms 4-7), 5,000 renders

Run it alone on idle cores: torch and OpenCV threads stall when anything else runs.

Prints, for each case, the single process (`--workers 2`: the streaming tiler,
the local render threads) against `--dask local:2` (two single-thread worker
processes on this machine), whether every output file's sha256 is equal, the
per-task overhead of the cluster, what a stripe reads and writes, the faults
(a worker SIGKILLed mid-run; the coordinator SIGKILLed and rerun), and the
scaling model T(N) = T_serial + max(W / (N r), bytes / B_storage) with its
terms measured here and the 10,000 km2 case predicted from them.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_tile import mosaic  # noqa: E402  (the same seeded GeoTIFFs bench_tile.py tiles)


def digests(folder: Path, extra: list[Path] = ()) -> dict[str, str]:
    out = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}
    out.update({p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in extra})
    return out


def storage_bandwidth(folder: Path, mb: int = 512) -> float:
    """Sequential write then read of ``mb`` MB with fsync, MB/s (the local disk: B_storage here)."""
    path = folder / "bandwidth.bin"
    block = os.urandom(1 << 20)
    t0 = time.perf_counter()
    with open(path, "wb") as fh:
        for _ in range(mb):
            fh.write(block)
        fh.flush()
        os.fsync(fh.fileno())
    write = mb / (time.perf_counter() - t0)
    path.unlink()
    return write


def task_overhead(executor, n: int = 400) -> float:
    """Milliseconds per no-op task through executor.imap (submit, run, collect, release)."""
    t0 = time.perf_counter()
    for _ in executor.imap(abs, list(range(n))):
        pass
    return 1000 * (time.perf_counter() - t0) / n


def tile_case(out: Path, size: int, zooms: list[int]) -> dict:
    from gtauav_build.cluster.pools import open_executor
    from gtauav_build.tiles.pyramid import TileOptions, tile_mosaic

    src = mosaic(out, size, seed=0)
    options = dict(zooms=zooms, offsets=[0, 128])
    one, two = out / f"one-{size}", out / f"dask-{size}"
    for d in (one, two):
        shutil.rmtree(d, ignore_errors=True)
    t0 = time.perf_counter()
    a = tile_mosaic(one, src, TileOptions(**options, workers=2))
    t_one = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open_executor("local:2") as ex:
        t_start = time.perf_counter() - t0
        overhead = task_overhead(ex)
        t1 = time.perf_counter()
        b = tile_mosaic(two, src, TileOptions(**options), executor=ex)
        t_dask = time.perf_counter() - t1
    same = digests(one / "satellite", [one / "tiles.parquet"]) == digests(two / "satellite", [two / "tiles.parquet"])
    w = b.stripe_work
    px = a.total * 256 ** 2  # tile pixels cut (both offsets, all levels)
    print(f"tile {size} px, zooms {zooms[0]}-{zooms[-1]}, offsets 0+128: {a.total} tiles")
    print(f"  --workers 2 (streaming)   {t_one:7.2f} s")
    print(f"  --dask local:2 (stripes)  {t_dask:7.2f} s  (+{t_start:.1f} s to start the cluster)  "
          f"ratio {t_dask / t_one:.2f}x the single process")
    print(f"  sha256 of all {a.total} tiles and tiles.parquet equal: {same}")
    print(f"  {b.stripes[0]} stripes; per stripe: {w['seconds'] / b.stripes[0]:.2f} s of a worker, "
          f"computes {w['bands_read'] / w['bands_owned']:.3f}x its own bands (the halo), reads "
          f"{w['bytes_read'] / b.stripes[0] / 1e6:.1f} MB and writes {w['bytes_written'] / b.stripes[0] / 1e6:.1f} MB; "
          f"task overhead {overhead:.1f} ms")
    return {"size": size, "t_one": t_one, "t_dask": t_dask, "t_start": t_start, "work": w, "stripes": b.stripes[0],
            "tiles": a.total, "px": px, "same": same, "overhead_ms": overhead, "src": src, "zooms": zooms}


def render_case(out: Path, views: int) -> None:
    from gtauav_build.cluster.pools import open_executor
    from gtauav_build.synth.mosaic import write_mosaic
    from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
    from gtauav_build.synth.render_run import RenderOptions, render_poses

    world = out / "render-world.tif"
    if not world.exists():
        write_mosaic(world, size=4096, gsd=0.5, seed=1)
    poses = out / f"render-poses-{views}.csv"
    write_poses(poses, sample_poses((500000, 4497952, 502048, 4500000), views, seed=4,
                                        ranges=PoseRanges(alt=(60, 150), width=512, height=384)), overwrite=True)
    one, two = out / "render-one", out / "render-dask"
    for d in (one, two):
        shutil.rmtree(d, ignore_errors=True)
    t0 = time.perf_counter()
    a = render_poses(one, world, poses, RenderOptions(workers=2))
    t_one = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open_executor("local:2") as ex:
        t_start = time.perf_counter() - t0
        t1 = time.perf_counter()
        render_poses(two, world, poses, executor=ex)
        t_dask = time.perf_counter() - t1
    same = digests(one / "drone" / "images") == digests(two / "drone" / "images")
    print(f"render {a.rendered} views of 512 x 384 from a 4096 px mosaic")
    print(f"  --workers 2 (threads)     {t_one:7.2f} s  {a.rendered / t_one:6.1f} views/s")
    print(f"  --dask local:2            {t_dask:7.2f} s  {a.rendered / t_dask:6.1f} views/s  (+{t_start:.1f} s to start) "
          f"ratio {t_dask / t_one:.2f}x")
    print(f"  sha256 of all {a.rendered} views equal: {same}")


def worker_fault(out: Path, case: dict) -> None:
    """A worker SIGKILLed once a few stripes are done: the run finishes, every byte as before."""
    from gtauav_build.cluster.pools import open_executor
    from gtauav_build.tiles.pyramid import TileOptions, tile_mosaic
    from gtauav_build.tiles.stripes import WORK_DIR

    target = out / "fault-worker"
    shutil.rmtree(target, ignore_errors=True)
    with open_executor("local:2") as ex:
        victim = next(iter(ex.client.run(os.getpid).values()))

        def kill():
            while not (target / WORK_DIR).is_dir() or len(list((target / WORK_DIR).glob("*.done.npz"))) < 2:
                time.sleep(0.01)
            os.kill(victim, signal.SIGKILL)

        killer = threading.Thread(target=kill, daemon=True)
        killer.start()
        b = tile_mosaic(target, case["src"], TileOptions(zooms=case["zooms"], offsets=[0, 128]), executor=ex)
    one = out / f"one-{case['size']}"
    same = digests(one / "satellite", [one / "tiles.parquet"]) == digests(target / "satellite",
                                                                          [target / "tiles.parquet"])
    print(f"fault: a worker SIGKILLed after 2 stripes: {b.stripes[2]} stripe(s) cut again of {b.stripes[0]}; "
          f"every byte equal: {same}")


def coordinator_fault(out: Path, case: dict) -> None:
    """The coordinator (a `gtauav tile --dask local:2` process) SIGKILLed mid-run, then run again."""
    from gtauav_build.tiles.stripes import WORK_DIR

    target = out / "fault-coordinator"
    shutil.rmtree(target, ignore_errors=True)
    cmd = [sys.executable, "-m", "gtauav_build.cli", "tile", str(case["src"]), str(target), "--zooms",
           f"{case['zooms'][0]}-{case['zooms'][-1]}", "--offset", "0", "--offset", "128", "--dask", "local:2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    while not (target / WORK_DIR).is_dir() or len(list((target / WORK_DIR).glob("*.done.npz"))) < case["stripes"] // 2:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(2)
    orphans = subprocess.run(["pgrep", "-s", str(proc.pid)], capture_output=True, text=True).stdout.split()
    done = len(list((target / WORK_DIR).glob("*.done.npz")))
    rerun = subprocess.run(cmd, capture_output=True, text=True)
    line = [s for s in rerun.stderr.splitlines() if "stripes cut" in s]
    one = out / f"one-{case['size']}"
    same = digests(one / "satellite", [one / "tiles.parquet"]) == digests(target / "satellite",
                                                                          [target / "tiles.parquet"])
    print(f"fault: the coordinator SIGKILLed with {done} of {case['stripes']} stripes done "
          f"({len(orphans)} of its worker processes left running 2 s later); the rerun: "
          f"{line[0].split('; ')[-2] if line else rerun.stderr[-300:]}; every byte equal: {same}")
    for pid in orphans:
        try:
            os.kill(int(pid), signal.SIGKILL)
        except ProcessLookupError:
            pass


def model(case: dict, bandwidth: float) -> None:
    """T(N) = T_serial + max(W / (N r), bytes / B): W / r is the stripes' summed worker seconds (one core each)."""
    w = case["work"]
    core_s = w["seconds"]  # W / r, core-seconds
    t_serial = case["t_dask"] - w["wall_in_phases"]
    per_px = core_s / case["px"]
    moved = w["bytes_written"] + w["bytes_read"]  # both cross the storage: the mosaic in, tiles and levels out
    bytes_per_px = moved / case["px"]
    predicted_2 = t_serial + max(core_s / 2, moved / 1e6 / bandwidth)
    print(f"model: T_serial {t_serial:.2f} s (coordinator: plan, markers, table, commit), W/r {core_s:.1f} "
          f"core-s ({per_px * 1e9:.1f} core-s per Gpx cut), {bytes_per_px:.3f} bytes read and written per px cut "
          f"({w['bytes_read'] / case['px']:.3f} read), B_storage {bandwidth:.0f} MB/s here (written with fsync)")
    print(f"  T(2) predicted {predicted_2:.1f} s, measured {case['t_dask']:.1f} s (the rest: phases waiting for "
          "their last stripe)")
    # 10,000 km2 at 0.3 m: 1.1e11 px at the finest level, 4/3 of it with the coarser levels, times the offsets
    region_px = 1e10 / 0.09 * 4 / 3 * 2
    cores = 16 * 32
    work = per_px * region_px
    io = bytes_per_px * region_px / 1e6
    serial = t_serial / case["tiles"] * (region_px / 65536)  # the coordinator's part grows with the tile count
    for b, what in ((bandwidth, "this machine's disk"), (5000.0, "an assumed parallel file system")):
        t = serial + max(work / cores, io / b)
        print(f"  10,000 km2 at 0.3 m, offsets 0+128 ({region_px:.2e} px): {work / 3600:.1f} core-h of work, "
              f"{io / 1e6:.2f} TB read and written; on 16 nodes x 32 cores with B = {b:.0f} MB/s ({what}): "
              f"T = {serial / 60:.1f} + max({work / cores / 60:.1f}, {io / b / 60:.1f}) = {t / 60:.0f} min "
              "(a model, not a measurement)")


def main() -> None:
    from gtauav_build.log import configure

    configure(-1)  # warnings only: no progress bars between the figures
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gta", action="store_true", help="24,576 px, zooms 4-7, and 5,000 renders")
    parser.add_argument("--out", type=Path, default=ROOT / "bench-out")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    size, zooms, views = (24576, [4, 5, 6, 7], 5000) if args.gta else (8192, [2, 3, 4, 5], 1000)
    bandwidth = storage_bandwidth(args.out)
    case = tile_case(args.out, size, zooms)
    render_case(args.out, views)
    worker_fault(args.out, case)
    coordinator_fault(args.out, case)
    model(case, bandwidth)


if __name__ == "__main__":
    main()
