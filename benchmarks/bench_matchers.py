"""Every matcher on the second world across the source gap: same sun, another sun, another season, oblique views.

    python benchmarks/bench_matchers.py                        # sift, orb, xfeat (builds bench-matchers/ once)
    python benchmarks/bench_matchers.py --matchers all --poses 60 --work bench-matchers-60   # and the LightGlue ones
    python benchmarks/bench_matchers.py --matchers sift,xfeat --no-warp   # matching without the ground warp

The world is the second generation's (synth map --world 2, seed 1, 2048 px at 0.5 m, 60 m of relief) with
its DSM and DEM. The satellite side is its true ortho under the sun at azimuth 160, elevation 50 (synth
ortho on the DSM), tiled at zooms 2-4 with offsets 0 and 128; for the season case the same world drawn in
winter (synth map --season winter: leaf-off trees, ploughed or sown parcels, dull grass) under that sun.
Drone views 192 x 144 (the quick demo's size), 80-200 m up, are rendered on the DSM (render --dsm --dem) and
paired on the DEM. Four cases, one dataset each:

- same sun: views pitch -90..-80 lit by the satellite's own sun (160, 50);
- other sun: the same poses, each view under its own seeded sun (the demo's setup);
- other season: the other-sun views against the winter tiles;
- oblique: views pitch -90..-45 (up to 45 degrees off nadir), each under its own sun.

Retrieval is an oracle (each query's embedding is its IoU with every tile), so every query with a positive
has one in its top K, and what is measured is matching alone: `gtauav localize --queries with-positive
--top-k K` (default 5), two workers. Printed per case and matcher: the share localized, the share within
5 m, the median and 90th percentile error of all queries (metres, to the footprint centre; a query not
localized counts at its top-1 tile's centre), wrong localizations (more than 25 m off), the time per query
(matching only, wall, 2 workers) and the peak resident memory of the localize process tree. Run it alone on
idle cores.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_pnp import above_sea_level, oracle_embeddings, run  # noqa: E402
from bench_real_flight import run_measured  # noqa: E402

GTAUAV = [sys.executable, "-m", "gtauav_build.cli"]
SUN = "160,50"
CASES = ("same sun", "other sun", "other season", "oblique")
ALL = ("sift", "orb", "xfeat", "xfeat-lg", "aliked-lg", "disk-lg")


def build(work: Path, n: int) -> dict[str, Path]:
    """The four cases' datasets (built once; a rerun reuses them)."""
    work.mkdir(parents=True, exist_ok=True)
    world, winter, dsm, dem = (work / n_ for n_ in ("world.tif", "winter.tif", "dsm.tif", "dem.tif"))
    sat, sat_winter = work / "sat.tif", work / "sat-winter.tif"
    if not sat_winter.exists():
        run("synth", "map", world, "--size", 2048, "--gsd", 0.5, "--world", 2, "--dsm-out", dsm, "--dem-out", dem,
            "--relief", 60, "--seed", 1, "--overwrite")
        run("synth", "map", winter, "--size", 2048, "--gsd", 0.5, "--world", 2, "--relief", 60, "--seed", 1,
            "--season", "winter", "--overwrite")
        run("synth", "ortho", world, sat, "--dem", dsm, "--sun", SUN, "--overwrite")
        run("synth", "ortho", winter, sat_winter, "--dem", dsm, "--sun", SUN, "--overwrite")
    out = {}
    for case in CASES:
        ds = work / case.replace(" ", "-")
        out[case] = ds
        if (ds / "pairs.parquet").exists():
            continue
        poses = work / ("poses-oblique.csv" if case == "oblique" else "poses.csv")
        if not poses.exists():
            pitch = (-90, -45) if case == "oblique" else (-90, -80)
            run("synth", "poses", "--mosaic", world, "--n", n, "--seed", 0, "--out", poses, "--alt", 80, 200,
                "--pitch", *pitch, "--width", 192, "--height", 144, "--overwrite")
            above_sea_level(poses, dem)
        run("tile", sat_winter if case == "other season" else sat, ds, "--zooms", "2-4", "--offset", 0, "--offset",
            128, "--overwrite")
        run("render", ds, "--mosaic", world, "--poses", poses, "--dsm", dsm, "--dem", dem, "--sun",
            SUN if case == "same sun" else "random", "--seed", 0, "--overwrite")
        run("pair", ds, "--poses", poses, "--dem", dem, "--test-fraction", 1, "--overwrite")
        oracle_embeddings(ds, ds / "oracle")
    return out


def measure(ds: Path, out: Path, matcher: str, k: int, extra: list[str]) -> dict:
    """One localize run, and its figures."""
    args = ["-q", "localize", str(ds), "--embeddings", str(ds / "oracle"), "--out", str(out), "--queries-from", "all",
            "--queries", "with-positive", "--top-k", str(k), "--matcher", matcher, "--workers", "2", "--overwrite",
            *extra]
    _, peak = run_measured(GTAUAV + args)
    m = json.loads((out / "metrics.json").read_text())
    t = pq.read_table(out / "localized.parquet", columns=["localized", "error_m"]).to_pydict()
    ok, err = np.array(t["localized"]), np.array(t["error_m"], np.float64)
    return {"queries": len(ok), "localized": float(ok.mean()), "within_5m": float(np.mean(ok & (err <= 5))),
            "median_m": float(np.median(err)), "p90_m": float(np.percentile(err, 90)),
            "wrong": int(np.sum(ok & (err > 25))), "s_per_query": m["seconds"]["match"] / max(len(ok), 1),
            "peak_mb": peak}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("bench-matchers"))
    ap.add_argument("--poses", type=int, default=160, help="poses per case (those with a positive are scored)")
    ap.add_argument("--matchers", default="sift,orb,xfeat", help="comma-separated, or 'all'")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--top-k", type=int, default=5)
    ap.add_argument("--no-warp", action="store_true", help="match without the ground warp and the second pass")
    a = ap.parse_args()
    matchers = ALL if a.matchers == "all" else tuple(a.matchers.split(","))
    extra = ["--no-ground-warp", "--no-second-pass", "--transform", "homography"] if a.no_warp else []
    datasets = build(a.work, a.poses)
    print(f"second world, 192 x 144 views, oracle retrieval, top {a.top_k}, 2 workers"
          + (", no ground warp, no second pass" if a.no_warp else ""))
    print(f"{'case':<13} {'matcher':<10} {'queries':>7} {'localized':>9} {'<=5 m':>7} {'median':>8} {'p90':>8} "
          f"{'wrong':>5} {'s/query':>8} {'peak':>8}")
    for case in a.cases.split(","):
        for matcher in matchers:
            r = measure(datasets[case], a.work / "loc" / f"{case.replace(' ', '-')}-{matcher}", matcher, a.top_k,
                        extra)
            print(f"{case:<13} {matcher:<10} {r['queries']:>7} {100 * r['localized']:>8.1f}% "
                  f"{100 * r['within_5m']:>6.1f}% {r['median_m']:>6.1f} m {r['p90_m']:>6.1f} m {r['wrong']:>5} "
                  f"{r['s_per_query']:>8.2f} {r['peak_mb']:>5.0f} MB", flush=True)


if __name__ == "__main__":
    main()
