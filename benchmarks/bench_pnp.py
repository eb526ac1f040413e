"""Localization on relief: the flat-ground homography against PnP on the DEM (`localize --dem`), by the camera's
3D error against its pose.

    python benchmarks/bench_pnp.py [--poses 80] [--relief 120] [--work DIR]

The world is the quick demo's (2048 px at 0.5 m) with a seeded relief DEM (synth map --dem, 2 m cells). Drone
views 512 x 384 at 100-150 m above the ground, pitch -90 to -60, are rendered on the DEM in 3D (`render --dem
--sun none`: the geometry alone), tiled at zooms 2-4 with offsets 0 and 128 and paired on the DEM. Retrieval is
an oracle (each query's embedding is its IoU with every tile), so what is measured is localization alone:
`localize --query-location camera --top-k 3` once without --dem (a homography of flat ground) and once with.
Printed for each: queries localized, the camera's 3D error (median, 90th percentile, within 2 m) and the error
of the point under the camera. Run it alone.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
GTAUAV = [sys.executable, "-m", "gtauav_build.cli"]


def run(*args) -> float:
    t0 = time.perf_counter()
    subprocess.run([*GTAUAV, "-q", *map(str, args)], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def oracle_embeddings(ds: Path, out: Path) -> Path:
    """queries.npy: each query's IoU with every tile; gallery.npy: one-hot tiles (retrieval by IoU)."""
    tiles = pq.read_table(ds / "tiles.parquet", columns=["tile_id"]).column("tile_id").to_pylist()
    queries = pq.read_table(ds / "queries.parquet", columns=["query_id"]).column("query_id").to_pylist()
    pairs = pq.read_table(ds / "pairs.parquet", columns=["query_id", "tile_id", "iou"]).to_pydict()
    t_index, q_index = {t: i for i, t in enumerate(tiles)}, {q: i for i, q in enumerate(queries)}
    emb = np.full((len(queries), len(tiles)), 1e-6, np.float32)
    for q, t, iou in zip(pairs["query_id"], pairs["tile_id"], pairs["iou"]):
        emb[q_index[q], t_index[t]] = iou
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "queries.npy", emb)
    np.save(out / "gallery.npy", np.eye(len(tiles), dtype=np.float32))
    return out


def summary(loc: Path) -> str:
    m = json.loads((loc / "metrics.json").read_text())
    t = pq.read_table(loc / "localized.parquet", columns=["localized", "error_m", "camera_error_m"]).to_pydict()
    ok = np.array(t["localized"])
    cam = np.array([np.nan if v is None else v for v in t["camera_error_m"]])[ok]
    ground = np.array(t["error_m"])[ok]
    cam = cam[np.isfinite(cam)]
    solved = m["camera"].get("pnp_solved")
    return (f"{ok.sum()} of {len(ok)} localized" + (f" ({solved} by PnP)" if solved is not None else "")
            + f"; camera 3D error median {np.median(cam):.2f} m, p90 {np.percentile(cam, 90):.2f} m, "
            f"within 2 m {100 * np.mean(cam <= 2):.1f}% (of {len(cam)}); point under the camera median "
            f"{np.median(ground):.2f} m, within 2 m {100 * np.mean(ground <= 2):.1f}%")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=80)
    ap.add_argument("--relief", type=float, default=120.0)
    ap.add_argument("--work", type=Path, default=None, help="keep the files here (default: a temporary folder)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        w = args.work or Path(tmp)
        w.mkdir(parents=True, exist_ok=True)
        world, dem, poses, ds = w / "world.tif", w / "dem.tif", w / "poses.csv", w / "ds"
        run("synth", "map", world, "--size", 2048, "--gsd", 0.5, "--dem", dem, "--relief", args.relief, "--overwrite")
        run("synth", "poses", "--mosaic", world, "--n", args.poses, "--seed", 0, "--out", poses, "--alt", 100, 150,
            "--pitch", -90, -60, "--overwrite")
        t_render = run("render", ds, "--mosaic", world, "--poses", poses, "--dem", dem, "--sun", "none", "--overwrite")
        run("tile", world, ds, "--zooms", "2-4", "--offset", 0, "--offset", 128, "--overwrite")
        run("pair", ds, "--poses", poses, "--dem", dem, "--test-fraction", 1, "--overwrite")
        emb = oracle_embeddings(ds, w / "oracle")
        for name, extra in (("homography (flat ground)", []), ("PnP on the DEM (--dem)", ["--dem", dem])):
            loc = w / ("loc-pnp" if extra else "loc-flat")
            t = run("localize", ds, "--embeddings", emb, "--out", loc, "--queries-from", "all", "--query-location",
                    "camera", "--top-k", 3, "--overwrite", *extra)
            print(f"{name}: {summary(loc)}; {t:.1f} s")
        print(f"render {args.poses} views on the DEM: {t_render:.1f} s")


if __name__ == "__main__":
    main()
