"""`gtauav track` on a rendered two-minute flight over the second world, against its truth.

    python benchmarks/bench_track.py                         # builds bench-track/ once, then tracks
    python benchmarks/bench_track.py --seconds 30 --work bench-track-30

The world is the second generation's (synth map --world 2, seed 1, 2048 px at 0.5 m: 1 km a side, with
its DSM). The map is its true ortho under the sun at azimuth 160, elevation 50 (synth ortho on the DSM),
tiled at zooms 1-4 and indexed with the packaged tf_efficientnet_lite0 at 64 px. The flight (synth flight)
is rendered from the world's unshaded view: a figure of eight at 8 m/s, 120 m up, the gimbal 20 degrees
off nadir, 640 x 360 at 30 fps, its DJI SRT beside it. So the drone sees the world without the map's sun
and shadows (the source gap of another sun).

Printed: frames, the share within 5 m of the truth (the point under the camera), the 95th percentile and
largest error, the frames flagged as jumps, how many positions came from the map, flow or prediction, the
tracker's frames per second (wall, the whole command but the interpreter's start), and the same video with
every processed frame matched to the map (--key-every one frame) on its first ``--baseline`` seconds: the
ratio of the two speeds is what flow between keyframes buys. Run it alone on idle cores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pyarrow import csv

GTAUAV = [sys.executable, "-m", "gtauav_build.cli", "-q"]


def run(*args) -> None:
    subprocess.run([*GTAUAV, *map(str, args)], check=True, stdout=subprocess.DEVNULL)


def build(work: Path, seconds: float, baseline: float) -> dict[str, Path]:
    """The map, its index and the flights (built once; a rerun reuses them)."""
    work.mkdir(parents=True, exist_ok=True)
    world, dsm, dem, sat = (work / n for n in ("world.tif", "dsm.tif", "dem.tif", "sat.tif"))
    ds, index = work / "ds", work / "index"
    if not (index / "index.json").exists():
        run("synth", "map", world, "--size", 2048, "--gsd", 0.5, "--world", 2, "--dsm-out", dsm, "--dem-out", dem,
            "--relief", 60, "--seed", 1, "--overwrite")
        run("synth", "ortho", world, sat, "--dem", dsm, "--sun", "160,50", "--overwrite")
        run("tile", sat, ds, "--zooms", "1-4", "--overwrite")
        run("index", ds, "--backbone", "tf_efficientnet_lite0", "--pretrained", "--img-size", 64, "--out", index,
            "--overwrite")
    videos = {}
    for name, length in (("flight", seconds), ("baseline", baseline)):
        video = work / f"{name}-{length:g}s.mp4"
        if not video.exists():
            run("synth", "flight", "--mosaic", world, "--out", video, "--seconds", length, "--overwrite")
        videos[name] = video
    return {"index": index, **videos}


def track(index: Path, video: Path, out: Path, *extra) -> tuple[dict, float]:
    t0 = time.perf_counter()
    run("track", index, video, "--out", out, "--fps", 10, "--overwrite", *extra)
    return json.loads((out / "summary.json").read_text()), time.perf_counter() - t0


def errors(out: Path, truth: Path) -> tuple[np.ndarray, list[dict]]:
    rows = csv.read_csv(out / "track.csv").to_pylist()
    t = {r["frame"]: r for r in csv.read_csv(truth).to_pylist()}
    err = np.array([np.hypot(r["x"] - t[r["frame"]]["x"], r["y"] - t[r["frame"]]["y"]) if r["x"] is not None
                    else np.inf for r in rows])
    return err, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("bench-track"))
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--baseline", type=float, default=10.0, help="Seconds of video matched frame by frame.")
    args = ap.parse_args()
    paths = build(args.work, args.seconds, args.baseline)
    s, wall = track(paths["index"], paths["flight"], args.work / "track")
    err, rows = errors(args.work / "track", paths["flight"].with_name(paths["flight"].stem + ".truth.csv"))
    print(f"track: {len(rows)} frames of {s['video_seconds']:.0f} s at 10 fps; within 5 m {np.mean(err < 5):.1%}, "
          f"p95 {np.percentile(err, 95):.2f} m, max {err.max():.2f} m, median {np.median(err):.2f} m; "
          f"{s['jumps']} jump(s); map {s['map_fixes']}, flow {s['flow']}, predicted {s['none']}")
    print(f"  {len(rows) / wall:.1f} frames/s wall ({wall:.1f} s, the model and tiles loaded once); "
          f"{s['keyframes']} keyframes at {s['seconds_per_keyframe']:.2f} s each, flow {s['seconds_flow']:.1f} s")
    b, bwall = track(paths["index"], paths["baseline"], args.work / "every-frame", "--key-every", 0.1)
    berr, brows = errors(args.work / "every-frame", paths["baseline"].with_name(paths["baseline"].stem + ".truth.csv"))
    print(f"every frame on the map ({args.baseline:g} s): {len(brows) / bwall:.1f} frames/s wall ({bwall:.1f} s), "
          f"{b['seconds_per_keyframe']:.2f} s a match; within 5 m {np.mean(berr < 5):.1%}, max {berr.max():.2f} m")
    print(f"speed ratio, track / every frame matched: {(len(rows) / wall) / (len(brows) / bwall):.1f}x")


if __name__ == "__main__":
    main()
