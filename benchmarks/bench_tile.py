"""Speed and memory of `gtauav tile` against `gdal2tiles.py -p raster`.

    python benchmarks/bench_tile.py              # 8192 px, zooms 2-5, vs gdal2tiles
    python benchmarks/bench_tile.py --gta        # also 24576 px (GTA-UAV's size), zooms 4-7

Both tools tile the same seeded GeoTIFF (written once into bench-out/). Wall
time and peak resident memory are measured per child process with wait4().
gdal2tiles comes from Debian's gdal-bin (`apt-get install gdal-bin`).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS in MB) of one command and the children it waited for."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"failed ({status}): {' '.join(cmd)}")
    return wall, usage.ru_maxrss / 1024


def mosaic(out: Path, size: int, seed: int) -> Path:
    # generated in a child: a big parent would inflate the children's peak RSS,
    # which Linux carries across fork and exec
    path = out / f"mosaic-{size}-seed{seed}.tif"
    if not path.exists():
        t0 = time.perf_counter()
        code = f"from gtauav_build.synth.mosaic import write_mosaic; write_mosaic({str(path)!r}, size={size}, gsd=0.45, seed={seed})"
        subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
        print(f"wrote {path} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return path


def count_files(folder: Path, suffix: str = ".png") -> int:
    return sum(1 for _ in folder.rglob(f"*{suffix}"))


def run_case(out: Path, size: int, zooms: str, peer: bool) -> None:
    src = mosaic(out, size, seed=0)
    ds = out / f"ds-{size}"
    shutil.rmtree(ds, ignore_errors=True)
    gt_cmd = [sys.executable, "-m", "gtauav_build.cli", "-q", "tile", str(src), str(ds), "--zooms", zooms, "--workers", "2"]
    wall, rss = measure(gt_cmd)
    n = count_files(ds / "satellite")
    print(f"{size} px, zooms {zooms}: gtauav tile     {wall:7.2f} s  {rss:7.0f} MB peak  {n} tiles  {n / wall:7.0f} tiles/s")
    if not peer:
        return
    if shutil.which("gdal2tiles.py") is None:
        print("gdal2tiles.py not found: apt-get install gdal-bin")
        return
    g2t = out / f"g2t-{size}"
    shutil.rmtree(g2t, ignore_errors=True)
    wall_g, rss_g = measure(["gdal2tiles.py", "-p", "raster", "-z", zooms, "--processes=2", "-q", str(src), str(g2t)])
    n_g = count_files(g2t)
    print(f"{size} px, zooms {zooms}: gdal2tiles.py   {wall_g:7.2f} s  {rss_g:7.0f} MB peak  {n_g} tiles")
    print(f"speed-up over gdal2tiles: {wall_g / wall:.1f}x   memory ratio: {rss / rss_g:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "bench-out")
    ap.add_argument("--gta", action="store_true", help="also tile a 24576 px mosaic at zooms 4-7 (slow to generate)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    run_case(args.out, 8192, "2-5", peer=True)
    if args.gta:
        run_case(args.out, 24576, "4-7", peer=False)


if __name__ == "__main__":
    main()
