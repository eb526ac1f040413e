"""Footprints on terrain: accuracy against dense sampling, and how many pair labels terrain changes.

1. Accuracy: rays cast on the synthetic relief (synth/relief.py) against an independent reference that samples
   each ray every 1.25 cm and bisects the first sign change; max and 99th percentile vertex error.
2. Labels: the quick demo's first world (2048 px at 0.5 m) with a 120 m relief DEM, 600 poses at 80-200 m, tiled at
   zooms 2-4 with offsets 0 and 128, paired three ways:
   - flat: today's rule, alt above flat ground;
   - dem-agl: alt above the ground under each camera, footprints on the DEM;
   - dem-takeoff: alt above a take-off point at the map's lowest corner (DJI's RelativeAltitude), on the DEM,
     against the flat pairing that reads the same numbers as heights above the ground.
   For each: pairs whose class (positive / semi-positive / none) differs from the flat pairing's, as a share
   of the pairs either has, and the mean |IoU change| over those pairs (a missing pair counts as IoU 0: below
   --semi it is not stored). The same for the second world (seed 1: 60 m of hills and a river valley), alt
   above the ground under each camera.
3. Time of `pair` flat against `pair --dem`, and of rendering 512 x 384 views flat against on the DEM, on one
   thread and on two (`render --workers 2`'s threads); the same on the second-generation world's DSM (houses and
   trees in 3D, 0.5 m cells). Run alone.

    python benchmarks/bench_terrain.py [--poses 600] [--relief 120]
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gtauav_build.geo.terrain import FunctionTerrain, cast_rays  # noqa: E402
from gtauav_build.pairing.build import PairOptions, build_pairs  # noqa: E402
from gtauav_build.synth.mosaic import write_mosaic  # noqa: E402
from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses  # noqa: E402
from gtauav_build.synth.relief import relief, write_dem  # noqa: E402
from gtauav_build.tiles.pyramid import TileOptions, build_pyramid  # noqa: E402
from gtauav_build.tiles.source import open_mosaic  # noqa: E402

ORIGIN = (500000.0, 4500000.0)


def accuracy(n: int, relief_m: float, grid=None) -> tuple[float, float]:
    """Vertex errors of cast_rays against dense sampling: on the analytic relief (the marcher with its
    45-degree rule), or on ``grid``, a DEM of it (sphere tracing with the grid's slope bound)."""
    rng = np.random.default_rng(0)
    lo, hi, steep = (0, 1000, 30) if grid is None else (300, 700, 60)  # on the DEM: footprints stay on it
    o = np.stack([rng.uniform(lo, hi, n) + ORIGIN[0], ORIGIN[1] - rng.uniform(lo, hi, n),
                  rng.uniform(80, 300, n) + relief_m], -1)
    az, down = rng.uniform(0, 2 * np.pi, n), rng.uniform(np.radians(steep), np.radians(90), n)
    d = np.stack([np.cos(down) * np.cos(az), np.cos(down) * np.sin(az), -np.sin(down)], -1)

    def f(x, y):
        return relief(x, y, 0, relief_m) if grid is None else grid.height(x, y)

    hits = cast_rays(o, d, FunctionTerrain(f, res=2.0) if grid is None else grid, max_range=1e5)
    err = []
    for i in range(n):
        ts = np.arange(0.0, 2000.0, 0.0125)
        p = o[i] + ts[:, None] * d[i]
        k = np.flatnonzero(p[:, 2] - f(p[:, 0], p[:, 1]) <= 0)[0]
        lo, hi = ts[k - 1], ts[k]
        for _ in range(50):
            mid = (lo + hi) / 2
            q = o[i] + mid * d[i]
            lo, hi = (lo, mid) if q[2] - f(q[0], q[1]) <= 0 else (mid, hi)
        err.append(np.hypot(*((o[i] + hi * d[i])[:2] - hits.xy[i])))
    return float(np.max(err)), float(np.percentile(err, 99))


def render_speed(world: Path, dem: Path, n: int = 20, flat: bool = True) -> dict:
    """Views per second at 512 x 384 on 1 and 2 threads (render's --workers): flat ground (``flat``), the same
    poses 150 m above the DEM (or DSM), and on it in sunlight (azimuth 135, elevation 45: shading and shadows)."""
    from concurrent.futures import ThreadPoolExecutor

    from pyproj import CRS

    from gtauav_build.geo.camera import intrinsics_from_fov
    from gtauav_build.geo.terrain import open_dem
    from gtauav_build.synth.render import Texture, render_view
    from gtauav_build.synth.sunlight import Sun

    with open_mosaic(world) as m:
        tex, bounds = Texture.from_mosaic(m), m.bounds
    terrain = open_dem(dem, CRS("EPSG:32633").to_wkt(), bounds)
    fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(60.0, 46.8, 512, 384))
    rng = np.random.default_rng(0)
    poses = []
    for _ in range(n):
        x, y = (bounds[0] + bounds[2]) / 2 + rng.uniform(-150, 150), (bounds[1] + bounds[3]) / 2 + rng.uniform(-150, 150)
        poses.append(dict(x=x, y=y, alt=150.0, cam_z=float(terrain.height(x, y)) + 150.0, roll=0.0,
                          pitch=rng.uniform(-90, -60), yaw=rng.uniform(-180, 180), fx=fx, fy=fy, cx=cx, cy=cy))
    render_view(tex, poses[0], 512, 384, terrain)  # the march is compiled (or loaded from numba's cache) here
    rates = {}
    for workers in (1, 2):
        for name, ground, sun in (("flat", None, None), ("dem", terrain, None), ("sun", terrain, Sun(135.0, 45.0)))[
                not flat:]:
            with ThreadPoolExecutor(workers) as pool:
                t0 = time.perf_counter()
                list(pool.map(lambda p: render_view(tex, p, 512, 384, ground, sun), poses))
                rates[name, workers] = n / (time.perf_counter() - t0)
    return rates


def labels(ds: Path) -> dict:
    t = pq.read_table(ds / "pairs.parquet", columns=["query_id", "tile_id", "iou", "label"]).to_pydict()
    return {(q, k): (iou, lab) for q, k, iou, lab in zip(t["query_id"], t["tile_id"], t["iou"], t["label"])}


def compare(a: dict, b: dict) -> tuple[float, float, int]:
    keys = set(a) | set(b)
    flips = sum((a.get(k, (0.0, "none"))[1] != b.get(k, (0.0, "none"))[1]) for k in keys)
    change = np.mean([abs(a.get(k, (0.0,))[0] - b.get(k, (0.0,))[0]) for k in keys])
    return flips / len(keys), float(change), len(keys)


def pair(ds: Path, poses: Path, **kw) -> tuple[dict, float, int]:
    t0 = time.perf_counter()
    s = build_pairs(ds, poses, PairOptions(**kw), overwrite=True)
    return labels(ds), time.perf_counter() - t0, s.accepted


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=600)
    ap.add_argument("--relief", type=float, default=120.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        world = write_mosaic(tmp / "world.tif", size=2048, gsd=0.5, seed=0)
        dem = write_dem(tmp / "dem.tif", 1024.0, 1024.0, ORIGIN, "EPSG:32633", seed=0, res=2.0, relief_m=args.relief)
        from pyproj import CRS

        from gtauav_build.geo.terrain import open_dem

        grid = open_dem(dem, CRS("EPSG:32633").to_wkt(), (ORIGIN[0], ORIGIN[1] - 1024, ORIGIN[0] + 1024, ORIGIN[1]))
        for name, g in (("the analytic relief", None), ("its 2 m DEM", grid)):
            mx, p99 = accuracy(300, args.relief, g)
            print(f"vertex error against dense sampling, 300 rays on {name} ({args.relief:g} m): max {mx * 1000:.2e} "
                  f"mm, 99th percentile {p99 * 1000:.2e} mm (target: 100 mm)")
        ds = tmp / "ds"
        with open_mosaic(world) as m:
            build_pyramid(m, ds, TileOptions(zooms=[2, 3, 4], offsets=[0, 128]))
            bounds = m.bounds
        p = sample_poses(bounds, args.poses, seed=0, ranges=PoseRanges(alt=(80.0, 200.0), width=192, height=144))
        flat_csv = tmp / "poses.csv"
        write_poses(flat_csv, p)
        flat, t_flat, n_flat = pair(ds, flat_csv)
        agl, t_dem, n_agl = pair(ds, flat_csv, dem=dem)
        # DJI: the same numbers measured from a take-off point in the map's lowest corner of the four
        corners = [(bounds[0] + 5, bounds[1] + 5), (bounds[0] + 5, bounds[3] - 5), (bounds[2] - 5, bounds[1] + 5),
                   (bounds[2] - 5, bounds[3] - 5)]
        low = min(corners, key=lambda c: relief(c[0], c[1], 0, args.relief))
        rows = list(csv.DictReader(open(flat_csv)))
        for r in rows:
            r.update(alt_ref="takeoff", takeoff_x=low[0], takeoff_y=low[1])
        dji_csv = tmp / "dji.csv"
        with open(dji_csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        takeoff, _, n_takeoff = pair(ds, dji_csv, dem=dem)
        rates = render_speed(world, dem)
        from gtauav_build.synth.world_files import write_world

        world2, dsm2, dem2 = tmp / "world2.tif", tmp / "dsm2.tif", tmp / "dem2.tif"
        write_world(world2, size=2048, gsd=0.5, seed=1, dsm=dsm2, dem=dem2)
        rates2 = render_speed(world2, dsm2, flat=False)
        # the demo's second world: its poses paired on flat ground and on its DEM
        ds2 = tmp / "ds2"
        with open_mosaic(world2) as m:
            build_pyramid(m, ds2, TileOptions(zooms=[2, 3, 4], offsets=[0, 128]))
        p2 = sample_poses(bounds, args.poses, seed=0, ranges=PoseRanges(alt=(80.0, 200.0), width=192, height=144))
        write_poses(tmp / "poses2.csv", p2)
        flat2, _, n_flat2 = pair(ds2, tmp / "poses2.csv")
        dem2_pairs, _, n_dem2 = pair(ds2, tmp / "poses2.csv", dem=dem2)
    for name, got, n in (("dem-agl", agl, n_agl), ("dem-takeoff", takeoff, n_takeoff)):
        share, change, union = compare(flat, got)
        print(f"{name}: {100 * share:.1f}% of {union} pairs change class against flat ground; mean |IoU change| "
              f"{change:.3f}; {n} of {args.poses} poses placed (flat: {n_flat})")
    share, change, union = compare(flat2, dem2_pairs)
    print(f"second world (seed 1, 60 m of relief and a valley), the quick demo's poses, --dem against flat ground: "
          f"{100 * share:.1f}% of {union} pairs change class; mean |IoU change| {change:.3f}; {n_dem2} of "
          f"{args.poses} poses placed (flat: {n_flat2})")
    print(f"pair: flat {t_flat:.2f} s, --dem {t_dem:.2f} s ({t_dem / t_flat:.1f}x) for {args.poses} poses")
    for w in (1, 2):
        print(f"render 512 x 384, {w} thread{'s' * (w > 1)}: flat {rates['flat', w]:.1f} views/s, on the DEM "
              f"{rates['dem', w]:.1f} views/s, on the DEM in sunlight {rates['sun', w]:.1f} views/s"
              + (" (target 20 views/s on 2 cores)" if w == 2 else ""))
    for w in (1, 2):
        print(f"render 512 x 384, {w} thread{'s' * (w > 1)}, on the second world's DSM (seed 1, 0.5 m cells: "
              f"houses, trees): {rates2['dem', w]:.1f} views/s, in sunlight {rates2['sun', w]:.1f} views/s")

if __name__ == "__main__":
    main()
