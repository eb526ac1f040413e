"""A DJI-like flight at full camera resolution: localize's matchers, and matching the photo as it is.

    python benchmarks/bench_real_flight.py                 # builds the world in bench-flight/ once (about 2 min)
    python benchmarks/bench_real_flight.py --matchers sift,xfeat,xfeat-lg --skip-old
    python benchmarks/bench_real_flight.py --work DIR --photos 18 --top-k 20
    python benchmarks/bench_real_flight.py --skip-old --locate   # and the same photos located with no GPS
    python benchmarks/bench_real_flight.py --skip-old --matchers sift --copies 10   # memory at 180 photos

The world is a 10,240 px synthetic orthophoto at 5 cm a pixel (512 m). A flight of
--photos nadir photos, 4000 x 2250 (a Phantom 3's 16:9 frame, 20 mm equivalent),
flies out along a survey line at 40 degrees and back at 220; each photo sees the
ground at 5 cm a pixel, so the level-2 tiles (0.5 m a pixel) are 10x coarser. The
return leg's metadata yaw is flipped by 180 degrees (as 6 of 18 photos of a real
Phantom 3 flight were). Steps, each with the CLI:
`gtauav render --size 4000x2250`, `gtauav tile --zooms auto --poses`, `gtauav pair
--test-fraction 1`, then `gtauav localize --queries-from all --query-location camera`
ranked zero-shot by the packaged ImageNet EfficientNet-Lite0, once per --matchers name
(warped onto the ground at the tile's scale: this code), and once with SIFT on the photo
as it is (the code before the tile's scale: DroneView.scales patched to full size).

Printed per run: localized share among the photos with a positive in their top K,
median and worst error of the localized ones (to the point under the camera),
flipped headings flagged (of the flipped ones) and false flags, wall time, and
the peak resident memory of the whole process tree (sampled every 50 ms).
With --copies K, localize runs on a dataset of the same photos linked K times each under other names
(DJI_0001_c2.JPG, ...) and paired again, so that memory can be compared at 18 and 18 K photos of one flight
(the survey line itself leaves the 512 m map beyond 60 photos); only the count localized, wall time and peak
memory are printed for it.
Run it alone on idle cores.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

W, H = 4000, 2250
FX = 20 * math.hypot(4000, 3000) / math.hypot(36, 24)
GSD = 0.05
SIZE = 10240
ORIGIN = (500000.0, 4500000.0)
GTAUAV = [sys.executable, "-m", "gtauav_build.cli"]
OLD = ("import sys; from gtauav_build.matching.match import DroneView; DroneView.scales = lambda self, *a: [1.0]; "
       "from gtauav_build.cli.main import cli; sys.argv = ['gtauav'] + sys.argv[1:]; cli()")


def tree_rss_mb(root: int) -> float:
    """Resident memory of ``root`` and all its descendants, MB (from /proc)."""
    parent, rss = {}, {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            parent[int(d)] = int(fields[1])
            rss[int(d)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, IndexError, ValueError):
            continue
    keep, grew = {root}, True
    while grew:
        new = {p for p, pp in parent.items() if pp in keep} - keep
        grew = bool(new)
        keep |= new
    return sum(rss.get(p, 0) for p in keep) / 1e6


def run_measured(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, peak tree RSS MB) of a command; a failure stops the benchmark with its output."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = 0.0
    while proc.poll() is None:
        peak = max(peak, tree_rss_mb(proc.pid))
        time.sleep(0.05)
    out, err = proc.communicate()
    if proc.returncode:
        sys.exit(f"failed: {' '.join(cmd)}\n{out}\n{err}")
    return time.perf_counter() - t0, peak


def flight(n: int) -> list[dict]:
    """Photos along a survey line out (heading 40) and back (220), 30 m between the legs."""
    out_n = n - n // 3
    cx, cy = ORIGIN[0] + SIZE * GSD / 2, ORIGIN[1] - SIZE * GSD / 2
    rows = []
    for i in range(n):
        back = i >= out_n
        k = (i - out_n) if back else i
        legs = n - out_n if back else out_n
        heading = 220.0 if back else 40.0
        along = (k - (legs - 1) / 2) * 18.0 * (-1 if back else 1)
        side = 15.0 if back else -15.0
        h = math.radians(40.0)
        x = cx + along * math.sin(h) + side * math.cos(h)
        y = cy + along * math.cos(h) - side * math.sin(h)
        rows.append(dict(image=f"DJI_{i + 1:04d}.JPG", x=x, y=y, alt=GSD * FX, roll=0.0, pitch=-90.0, yaw=heading,
                         fx=FX, fy=FX, cx=W / 2, cy=H / 2, width=W, height=H, flipped=back))
    return rows


def write_poses(path: Path, rows: list[dict], flip: bool) -> Path:
    cols = ["image", "x", "y", "alt", "roll", "pitch", "yaw", "fx", "fy", "cx", "cy", "width", "height"]
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for r in rows:
            yaw = (r["yaw"] + 180.0) % 360.0 if flip and r["flipped"] else r["yaw"]
            f.write(",".join(str(yaw if c == "yaw" else r[c]) for c in cols) + "\n")
    return path


def build(work: Path, n: int) -> Path:
    from gtauav_build.synth.mosaic import write_mosaic

    work.mkdir(parents=True, exist_ok=True)
    world = work / "world.tif"
    if not world.exists():
        t0 = time.perf_counter()
        write_mosaic(world, size=SIZE, gsd=GSD, seed=7)
        print(f"world: {SIZE} px at {GSD} m, {time.perf_counter() - t0:.0f} s")
    rows = flight(n)
    truth = write_poses(work / "poses_true.csv", rows, flip=False)
    meta = write_poses(work / "poses.csv", rows, flip=True)
    ds = work / "ds"
    if not (ds / "queries.parquet").exists():
        for cmd in (["tile", world, ds, "--zooms", "auto", "--poses", meta],
                    ["render", ds, "--mosaic", world, "--poses", truth, "--style", "mild"],
                    ["pair", ds, "--poses", meta, "--test-fraction", "1"]):
            t, _ = run_measured(GTAUAV + ["-q"] + [str(c) for c in cmd])
            print(f"gtauav {cmd[0]}: {t:.0f} s")
            if cmd[0] == "render":  # the photos stand as a camera wrote them: no record of the pose they were drawn
                (ds / "drone" / "renders.parquet").unlink()  # from (pair would refuse the flipped yaws' rows)
    return ds


def copies(ds: Path, work: Path, k: int) -> Path:
    """The dataset with each photo linked ``k`` times under other names, paired again (tiles shared by links)."""
    import csv
    import shutil

    many = work / f"ds-x{k}"
    if (many / "queries.parquet").exists():
        return many
    shutil.rmtree(many, ignore_errors=True)
    shutil.copytree(ds, many, copy_function=os.link)
    rows = list(csv.DictReader(open(work / "poses.csv")))
    images = many / "drone" / "images"
    with open(work / f"poses_x{k}.csv", "w", newline="") as f:
        out = csv.DictWriter(f, fieldnames=list(rows[0]))
        out.writeheader()
        for r in rows:
            out.writerow(r)
            for c in range(2, k + 1):
                name = f"{Path(r['image']).stem}_c{c}.JPG"
                os.link(images / r["image"], images / name)
                out.writerow({**r, "image": name})
    t, _ = run_measured(GTAUAV + ["-q", "pair", str(many), "--poses", str(work / f"poses_x{k}.csv"), "--test-fraction",
                                  "1", "--overwrite"])
    print(f"gtauav pair ({len(rows) * k} photos): {t:.0f} s")
    return many


def localize_args(ds: Path, out: Path, k: int, matcher: str) -> list[str]:
    """`gtauav localize`'s arguments: zero-shot ranking of every photo, the camera's position as the truth."""
    return [str(ds), "--backbone", "tf_efficientnet_lite0", "--pretrained", "--queries-from", "all", "--top-k", str(k),
            "--query-location", "camera", "--out", str(out), "--overwrite", "--matcher", matcher]


def localize(ds: Path, out: Path, k: int, old: bool, matcher: str = "sift") -> dict:
    args = localize_args(ds, out, k, matcher)
    if old:  # as the code before the tile's scale matched: no warp, no second pass, a homography
        args += ["--no-ground-warp", "--no-second-pass", "--transform", "homography"]
    cmd = [sys.executable, "-c", OLD, "-q", "localize", *args] if old else GTAUAV + ["-q", "localize", *args]
    wall, peak = run_measured(cmd)
    rows = pq.read_table(out / "localized.parquet").to_pylist()
    with_pos = [r for r in rows if r["positive_in_top_k"]]
    ok = [r for r in with_pos if r["localized"]]
    err = np.array([r["error_m"] for r in ok])
    flipped = {r["image"] for r in flight(len(rows)) if r["flipped"]}
    flagged = {r["query_id"] + ".JPG" for r in rows if r.get("heading_disagrees")}
    compared = {r["query_id"] + ".JPG" for r in rows if r.get("heading_disagrees") is not None}
    return {"photos": len(rows), "localized_all": sum(r["localized"] for r in rows),
            "with_error": sum(math.isfinite(r["error_m"]) for r in rows),
            "with_positive_in_top_k": len(with_pos), "localized": len(ok),
            "median_m": float(np.median(err)) if len(err) else None, "max_m": float(err.max()) if len(err) else None,
            "flipped_flagged": f"{len(flagged & flipped)} of {len(flipped & compared)}",
            "false_flags": len(flagged - flipped), "wall_s": wall, "peak_mb": peak,
            "metrics": json.loads((out / "metrics.json").read_text())["seconds"]}


def locate_runs(ds: Path, work: Path, k: int) -> None:
    """`gtauav index` once, then `gtauav locate` on the photos with every position stripped (rendered
    views carry no metadata at all: --altitude, --assume-nadir and --hfov say what the flight plan
    says), over the whole gallery and with --sequence; errors against the poses they were rendered from."""
    import csv

    hfov = math.degrees(2 * math.atan(W / 2 / FX))
    index = work / "index"
    t, peak = run_measured(GTAUAV + ["-q", "index", str(ds), "--backbone", "tf_efficientnet_lite0", "--pretrained",
                                     "--out", str(index), "--overwrite"])
    print(f"gtauav index: {t:.1f} s, peak {peak:.0f} MB")
    truth = {r["image"]: r for r in csv.DictReader(open(work / "poses_true.csv"))}
    positives: dict[str, set] = {}
    for p in pq.read_table(ds / "pairs.parquet").to_pylist():
        if p["label"] == "positive":
            positives.setdefault(p["query_id"] + ".JPG", set()).add(p["tile_id"])
    print(f"{'gtauav locate':<34} {'within 5 m (positive in top K)':>31} {'all photos':>11} {'s/photo':>8} {'peak':>8}")
    for label, extra in (("whole gallery", []), ("--sequence", ["--sequence"])):
        out = work / ("fixes-seq" if extra else "fixes")
        t, peak = run_measured(GTAUAV + ["-q", "locate", str(index), str(ds / "drone" / "images"), "--out", str(out),
                                         "--top-k", str(k), "--altitude", f"{GSD * FX:.3f}", "--assume-nadir",
                                         "--hfov", f"{hfov:.4f}", "--overwrite", *extra])
        rows = pq.read_table(out / "fixes.parquet").to_pylist()
        ok, ok_pos, n_pos = 0, 0, 0
        for r in rows:
            name = Path(r["image"]).name
            err = (math.hypot(r["x"] - float(truth[name]["x"]), r["y"] - float(truth[name]["y"]))
                   if r["localized"] else math.inf)
            has = bool(positives.get(name, set()) & set(r["candidates"]))
            ok += err < 5
            n_pos += has
            ok_pos += has and err < 5
        print(f"{label:<34} {ok_pos:>14} of {n_pos:<14} {ok:>4} of {len(rows):<4} {t / len(rows):>8.2f} {peak:>6.0f} MB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("bench-flight"))
    ap.add_argument("--photos", type=int, default=18)
    ap.add_argument("--top-k", type=int, default=20)
    ap.add_argument("--matchers", default="sift,xfeat", help="localize --matcher of each run, comma-separated.")
    ap.add_argument("--skip-old", action="store_true", help="Only this code (the full-size run takes minutes).")
    ap.add_argument("--copies", type=int, default=1, help="Also localize the photos linked this many times each "
                    "under other names (memory against the number of photos).")
    ap.add_argument("--locate", action="store_true", help="Also `gtauav index` and `gtauav locate` the photos, "
                    "positions stripped, whole gallery and --sequence.")
    a = ap.parse_args()
    ds = build(a.work, a.photos)
    runs = [(f"{m}, tile's scale", False, m) for m in a.matchers.split(",")]
    runs += [] if a.skip_old else [("sift, photo as it is (before)", True, "sift")]
    print(f"{a.photos} photos {W} x {H}, tiles 10x coarser, top-{a.top_k}, zero-shot EfficientNet-Lite0")
    print(f"{'matching':<26} {'localized':>14} {'median':>8} {'worst':>8} {'flips flagged':>14} {'false':>6} "
          f"{'wall':>7} {'peak RSS':>9}")
    res = {}
    for label, old, matcher in runs:
        r = localize(ds, a.work / ("loc-old" if old else f"loc-{matcher}"), a.top_k, old, matcher)
        res[label] = r
        med = "-" if r["median_m"] is None else f"{r['median_m']:.2f} m"
        worst = "-" if r["max_m"] is None else f"{r['max_m']:.2f} m"
        print(f"{label:<26} {r['localized']:>5} of {r['with_positive_in_top_k']:<5} {med:>8} {worst:>8} "
              f"{r['flipped_flagged']:>14} {r['false_flags']:>6} {r['wall_s']:>6.1f}s {r['peak_mb']:>7.0f} MB")
    for label, r in res.items():
        print(f"{label}: {r['photos']} rows, {r['with_error']} with an error, {r['localized_all']} localized in all")
    for label, old, _ in runs[1:]:
        base, r = res[runs[0][0]], res[label]
        print(f"ratio ({label} / {runs[0][0]}): wall {r['wall_s'] / base['wall_s']:.2f}x, "
              f"peak memory {r['peak_mb'] / base['peak_mb']:.2f}x")
    if a.copies > 1:
        many = copies(ds, a.work, a.copies)
        for m in a.matchers.split(","):
            out = a.work / f"loc-{m}-x{a.copies}"
            wall, peak = run_measured(GTAUAV + ["-q", "localize", *localize_args(many, out, a.top_k, m)])
            rows = pq.read_table(out / "localized.parquet").to_pylist()
            print(f"{m}, {len(rows)} photos (each {a.copies} times): {sum(r['localized'] for r in rows)} localized, "
                  f"{wall:.1f} s, peak {peak:.0f} MB")
    if a.locate:
        locate_runs(ds, a.work, a.top_k)


if __name__ == "__main__":
    main()
