"""`gtauav track` on rendered flights over the second world, against their truth: flat and in 3D.

    python benchmarks/bench_track.py                         # every case; builds bench-track/ once, then tracks
    python benchmarks/bench_track.py --case village          # one case: flat, village or mixed
    python benchmarks/bench_track.py --seconds 30 --work bench-track-30

**flat** (the first case, as before):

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
ratio of the two speeds is what flow between keyframes buys.

**3D** (synth flight --dsm: rendered on the world's DSM by `render`'s ray caster, walls, leaning roofs, trees and
their cast shadows under the flight's sun; the map a true ortho under another sun; 60 s at 10 fps):

- **village**: seed 5 (a town fills the middle), relief 20 m; the flight 80 m above its take-off point, the gimbal
  10 degrees off nadir, 320 x 240, hfov 60; map sun 160,50, flight sun 100,35 (long shadows the other way); also
  tracked with --start at the true first position;
- **mixed**: seed 7 (a village, fields, a forest, a river), relief 40 m; 120 m up, 25 degrees off nadir, survey
  lines, 480 x 360, hfov 70; map sun 200,55, flight sun 250,40.

Printed for each: the share of frames within 5 m, p95, max and median error; calibration (the share of frames
whose error is within their reported 90% radius, uncertainty_m) and the frames more than 20 m off that it does
not cover; accepted map fixes more than 20 m off; fixes, refusals, re-localizations, the drift rate the flight
showed; frames a second (wall). Run it alone on idle cores.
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


CASES_3D = {
    "village": dict(seed=5, relief=20, map_sun="160,50", sun="100,35", alt=80, tilt=10, size="320x240", hfov=60,
                    path="curve", start=True),
    "mixed": dict(seed=7, relief=40, map_sun="200,55", sun="250,40", alt=120, tilt=25, size="480x360", hfov=70,
                  path="lines", start=False),
}


def build_map(work: Path, seed: int, relief: float, sun: str) -> dict[str, Path]:
    """A second-generation world (2048 px at 0.5 m), its DSM and DEM, its true ortho under ``sun``, tiled at zooms 1-4
    and indexed with the packaged tf_efficientnet_lite0 at 64 px (built once)."""
    work.mkdir(parents=True, exist_ok=True)
    world, dsm, dem, sat = (work / n for n in ("world.tif", "dsm.tif", "dem.tif", "sat.tif"))
    ds, index = work / "ds", work / "index"
    if not (index / "index.json").exists():
        run("synth", "map", world, "--size", 2048, "--gsd", 0.5, "--world", 2, "--dsm-out", dsm, "--dem-out", dem,
            "--relief", relief, "--seed", seed, "--overwrite")
        run("synth", "ortho", world, sat, "--dem", dsm, "--sun", sun, "--overwrite")
        run("tile", sat, ds, "--zooms", "1-4", "--overwrite")
        run("index", ds, "--backbone", "tf_efficientnet_lite0", "--pretrained", "--img-size", 64, "--out", index,
            "--overwrite")
    return {"world": world, "dsm": dsm, "dem": dem, "index": index}


def build(work: Path, seconds: float, baseline: float) -> dict[str, Path]:
    """The flat case's map, its index and the flights (built once; a rerun reuses them)."""
    paths = build_map(work, 1, 60, "160,50")
    videos = {}
    for name, length in (("flight", seconds), ("baseline", baseline)):
        video = work / f"{name}-{length:g}s.mp4"
        if not video.exists():
            run("synth", "flight", "--mosaic", paths["world"], "--out", video, "--seconds", length, "--overwrite")
        videos[name] = video
    return {"index": paths["index"], **videos}


def build_3d(work: Path, case: dict, seconds: float) -> dict[str, Path]:
    """A 3D case's map and its flight on the DSM (built once)."""
    paths = build_map(work, case["seed"], case["relief"], case["map_sun"])
    video = work / f"flight-{seconds:g}s.mp4"
    if not video.exists():
        run("synth", "flight", "--mosaic", paths["world"], "--out", video, "--dsm", paths["dsm"], "--dem",
            paths["dem"], "--sun", case["sun"], "--alt", case["alt"], "--tilt", case["tilt"], "--size", case["size"],
            "--hfov", case["hfov"], "--path", case["path"], "--fps", 10, "--seconds", seconds, "--overwrite")
    return {"index": paths["index"], "flight": video}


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


def report(name: str, s: dict, err: np.ndarray, rows: list[dict], wall: float) -> None:
    radius = np.array([r["uncertainty_m"] if r["uncertainty_m"] is not None else -1.0 for r in rows])
    fixes = np.array([r["source"] == "map" for r in rows])
    covered = err <= radius
    print(f"{name}: {len(rows)} frames of {s['video_seconds']:.0f} s at 10 fps; within 5 m {np.mean(err < 5):.1%}, "
          f"p95 {np.percentile(err, 95):.2f} m, max {err.max():.2f} m, median {np.median(err):.2f} m; "
          f"{s['jumps']} jump(s); map {s['map_fixes']}, flow {s['flow']}, predicted {s['none']}")
    print(f"  calibration: {covered.mean():.1%} of frames within their 90% radius (median radius "
          f"{np.median(radius[radius >= 0]) if (radius >= 0).any() else float('nan'):.1f} m); "
          f"{int(np.sum((err > 20) & ~covered))} frame(s) more than 20 m off outside it; accepted fixes more than "
          f"20 m off: {int(np.sum(fixes & (err > 20)))} of {int(fixes.sum())}")
    print(f"  {s['keyframes']} keyframes, {s['fixes_refused']} fixes refused, {s['relocalizations']} re-localization(s), "
          f"{s['restarts']} restart(s); drift {s['drift_rate_m_per_m']:.3f} m/m ({s['drift_observations']} observed); "
          f"longest without a fix {s['longest_without_fix_s']:.1f} s")
    print(f"  {len(rows) / wall:.1f} frames/s wall ({wall:.1f} s, the model and tiles loaded once); "
          f"{s['seconds_per_keyframe']:.2f} s a keyframe, flow {s['seconds_flow']:.1f} s")


def truth_of(video: Path) -> Path:
    return video.with_name(video.stem + ".truth.csv")


def flat(args) -> None:
    paths = build(args.work, args.seconds, args.baseline)
    s, wall = track(paths["index"], paths["flight"], args.work / "track")
    err, rows = errors(args.work / "track", truth_of(paths["flight"]))
    report("flat", s, err, rows, wall)
    b, bwall = track(paths["index"], paths["baseline"], args.work / "every-frame", "--key-every", 0.1)
    berr, brows = errors(args.work / "every-frame", truth_of(paths["baseline"]))
    print(f"every frame on the map ({args.baseline:g} s): {len(brows) / bwall:.1f} frames/s wall ({bwall:.1f} s), "
          f"{b['seconds_per_keyframe']:.2f} s a match; within 5 m {np.mean(berr < 5):.1%}, max {berr.max():.2f} m")
    print(f"speed ratio, track / every frame matched: {(len(rows) / wall) / (len(brows) / bwall):.1f}x")


def in_3d(args, name: str) -> None:
    case = CASES_3D[name]
    work = args.work / name
    paths = build_3d(work, case, args.seconds_3d)
    truth = truth_of(paths["flight"])
    s, wall = track(paths["index"], paths["flight"], work / "track")
    err, rows = errors(work / "track", truth)
    report(name, s, err, rows, wall)
    if case["start"]:
        t0 = csv.read_csv(truth).to_pylist()[0]
        s, wall = track(paths["index"], paths["flight"], work / "track-start", "--start", f"{t0['lat']},{t0['lon']}")
        err, rows = errors(work / "track-start", truth)
        report(f"{name}, --start at the true start", s, err, rows, wall)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("bench-track"))
    ap.add_argument("--case", choices=["all", "flat", *CASES_3D], default="all")
    ap.add_argument("--seconds", type=float, default=120.0, help="The flat flight's length.")
    ap.add_argument("--seconds-3d", type=float, default=60.0, help="The 3D flights' length.")
    ap.add_argument("--baseline", type=float, default=10.0, help="Seconds of video matched frame by frame.")
    args = ap.parse_args()
    if args.case in ("all", "flat"):
        flat(args)
    for name in CASES_3D:
        if args.case in ("all", name):
            in_3d(args, name)


if __name__ == "__main__":
    main()
