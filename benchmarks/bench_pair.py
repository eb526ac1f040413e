"""Speed of `gtauav pair` at GTA-UAV scale, checked against a brute-force reference.

    python benchmarks/bench_pair.py [--poses 33763] [--check 40] [--peer 100]

The map is GTA-UAV's: 24576 px at 0.45 m (11,059 m square), tiled at zooms
4-7 (21,760 tiles). Only the tile index is written (pairing needs no pixels).
Poses follow the paper's ranges: altitude 80-650 m, pitch -100..-80, roll
-10..10, yaw -180..180 (hfov 60, 4:3).

Printed: wall time of the whole `build_pairs` call and of each stage, poses/s;
a per-image peer in the style of the official pairing script (shapely, one
tile at a time, 13 x 13 tiles around the drone at each level); and a check
that our pairs for --check random poses equal a brute-force search over every
tile with shapely (same set, IoU to 1e-9).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gtauav_build.pairing.build import PairOptions, build_pairs  # noqa: E402
from gtauav_build.synth.poses import sample_poses, write_poses  # noqa: E402
from gtauav_build.tables.manifest import update_section  # noqa: E402
from gtauav_build.tiles.grid import TileGrid  # noqa: E402
from gtauav_build.tiles.pyramid import write_tiles_table  # noqa: E402

SIZE_M = 24576 * 0.45
ZOOMS = [4, 5, 6, 7]


def make_index(ds: Path) -> TileGrid:
    grid = TileGrid(0.0, SIZE_M, SIZE_M, SIZE_M, 256)
    rows = []
    for z in ZOOMS:
        n = 2**z
        for y in range(n):
            for x in range(n):
                rows.append((z, 0, x, y, f"satellite/{z}_0_{x}_{y}.png", 1.0))
    ds.mkdir(parents=True, exist_ok=True)
    write_tiles_table(ds, grid, rows, None)
    update_section(ds, "tiles", {"status": "complete", "crs_wkt": None, "grid": grid.to_dict()}, crs_wkt=None)
    return grid


def official_style(poses: dict, grid: TileGrid, n: int, semi: float) -> float:
    """ms per image: shapely polygons, one tile at a time, 13 x 13 around the drone per level."""
    from gtauav_build.geo.camera import Intrinsics, intrinsics_from_fov
    from gtauav_build.geo.footprint import footprints

    fx, fy, cx, cy = intrinsics_from_fov(poses["hfov"][:n], poses["vfov"][:n], poses["width"][:n], poses["height"][:n])
    fp = footprints(poses["x"][:n], poses["y"][:n], poses["alt"][:n], poses["roll"][:n], poses["pitch"][:n],
                    poses["yaw"][:n], Intrinsics(fx, fy, cx, cy, poses["width"][:n], poses["height"][:n]), 1e7)
    t0 = time.perf_counter()
    for i in range(n):
        poly = shapely.Polygon(fp.corners[i])
        for z in ZOOMS:
            tx, ty = grid.tile_for_point(z, 0, poses["x"][i], poses["y"][i])
            for y in range(ty - 6, ty + 7):
                for x in range(tx - 6, tx + 7):
                    b = grid.tile_bounds(z, 0, x, y)
                    box = shapely.box(b.minx, b.miny, b.maxx, b.maxy)
                    inter = poly.intersection(box).area
                    _ = inter / (poly.area + box.area - inter) > semi
    return (time.perf_counter() - t0) / n * 1000


def brute_force_check(ds: Path, k: int, seed: int) -> str:
    import pyarrow.parquet as pq

    q = pq.read_table(ds / "queries.parquet").to_pylist()
    pairs = pq.read_table(ds / "pairs.parquet").to_pylist()
    tiles = pq.read_table(ds / "tiles.parquet")
    boxes = shapely.box(*(tiles.column(c).to_numpy() for c in ("minx", "miny", "maxx", "maxy")))
    ids = np.asarray(tiles.column("tile_id").to_pylist())
    ours: dict = {}
    for p in pairs:
        ours.setdefault(p["query_id"], {})[p["tile_id"]] = p["iou"]
    rng = np.random.default_rng(seed)
    worst = 0.0
    for i in rng.choice(len(q), size=min(k, len(q)), replace=False):
        r = q[i]
        poly = shapely.Polygon([(r[f"corner_{c}_x"], r[f"corner_{c}_y"]) for c in ("tl", "tr", "br", "bl")])
        inter = shapely.area(shapely.intersection(poly, boxes))
        iou = inter / (poly.area + shapely.area(boxes) - inter)
        hit = iou > 0.14
        ref = dict(zip(ids[hit], iou[hit]))
        got = ours.get(r["query_id"], {})
        if set(ref) != set(got):
            return f"MISMATCH for {r['query_id']}: {sorted(set(ref) ^ set(got))[:5]}"
        worst = max([worst] + [abs(ref[t] - got[t]) for t in ref])
    return f"identical pair sets for {k} random poses; max |IoU difference| {worst:.1e}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=33763)
    ap.add_argument("--check", type=int, default=40, help="poses checked against the brute-force reference")
    ap.add_argument("--peer", type=int, default=100, help="poses timed with the official-style loop")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(tmp) / "ds"
        grid = make_index(ds)
        poses = sample_poses((0.0, 0.0, SIZE_M, SIZE_M), args.poses, seed=0)
        csv = Path(tmp) / "poses.csv"
        write_poses(csv, poses)
        summary = build_pairs(ds, csv, PairOptions())
        total = summary.seconds
        print(f"{args.poses} poses x {len(ZOOMS)} levels ({sum(4**z for z in ZOOMS)} tiles): "
              f"{total:.2f} s, {args.poses / total:,.0f} poses/s")
        for name, s in summary.stage_seconds.items():
            print(f"  {name:12s} {s:6.2f} s")
        man = json.loads((ds / "dataset.json").read_text())["pairing"]["counts"]
        print(f"  pairs: {man['pairs']} ({man['positive_pairs']} positive, {man['semipositive_pairs']} semi-positive)")
        if args.peer:
            ms = official_style(poses, grid, args.peer, 0.14)
            ours_ms = total / args.poses * 1000
            print(f"official-style loop: {ms:.1f} ms per image ({ms * args.poses / 1000 / 60:.1f} min for the set); "
                  f"ours {ours_ms:.3f} ms per image on 2 cores -> {ms / ours_ms:.0f}x")
        if args.check:
            print(brute_force_check(ds, args.check, seed=1))


if __name__ == "__main__":
    main()
