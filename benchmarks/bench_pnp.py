"""Localization on relief: the flat-ground homography against PnP on the DEM (`localize --dem`), by the camera's
3D error against its pose.

    python benchmarks/bench_pnp.py [--poses 80] [--relief 120] [--work DIR]
    python benchmarks/bench_pnp.py --world 2          # the second-generation world: houses and trees in 3D

The world is the quick demo's (2048 px at 0.5 m) with a seeded relief DEM (synth map --dem, 2 m cells). Drone
views 512 x 384 at 100-150 m above the ground, pitch -90 to -60, are rendered on the DEM in 3D (`render --dem
--sun none`: the geometry alone), tiled at zooms 2-4 with offsets 0 and 128 and paired on the DEM. Retrieval is
an oracle (each query's embedding is its IoU with every tile), so what is measured is localization alone:
`localize --query-location camera --top-k 3` once without --dem (a homography of flat ground) and once with.
Printed for each: queries localized, the camera's 3D error (median, 90th percentile, within 2 m) and the error
of the point under the camera. Run it alone.

With --world 2 the world is the second generation's (seed 1, 60 m of relief): the satellite side is its true
ortho under the sun at azimuth 160, elevation 50 (`synth ortho`), the views are rendered on its DSM, each under
its own seeded sun (`render --dem DSM`), the pairs are made on its DEM, and PnP lifts tile pixels onto the DSM.
It also prints the parallax the views hold: for each view, a homography fitted by least squares to where 32 x 24
of its pixels meet the DSM (the true ground points), and the residuals in view pixels, for the DSM and for the
DEM alone (the terrain's share).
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


def above_sea_level(poses: Path, dem: Path) -> None:
    """Rewrite the poses' altitudes above the ground (the DEM) as heights in the DEM's datum (alt_ref asl), so
    render on a DSM, pair on the DEM and localize all place each camera alike (above a roof is not above the
    ground)."""
    import csv

    import rasterio

    rows = list(csv.DictReader(open(poses)))
    with rasterio.open(dem) as src:
        z = [v[0] for v in src.sample([(float(r["x"]), float(r["y"])) for r in rows])]
    for r, ground in zip(rows, z):
        r["alt"], r["alt_ref"] = f"{float(r['alt']) + float(ground):.4f}", "asl"
    with open(poses, "w", newline="") as fh:
        out = csv.DictWriter(fh, fieldnames=list(rows[0]))
        out.writeheader()
        out.writerows(rows)


def parallax(world: Path, surfaces: dict, poses: Path, size=(512, 384)) -> dict:
    """Per surface, the residuals (view pixels) of the best homography from 32 x 24 pixels of each view to where
    they meet that surface: 0 for a plane, more the more the view's ground departs from one."""
    import cv2
    from pyproj import CRS

    sys.path.insert(0, str(ROOT))
    from gtauav_build.geo.terrain import open_dem
    from gtauav_build.pairing.poses import load_poses
    from gtauav_build.synth.render import terrain_points

    p = load_poses(poses)
    out = {}
    for name, path in surfaces.items():
        import rasterio

        with rasterio.open(world) as src:
            bounds = tuple(src.bounds)
        grid = open_dem(path, CRS("EPSG:32633").to_wkt(), bounds)
        res = []
        for i in np.flatnonzero(p.ok):
            from gtauav_build.geo.camera import resolve_intrinsics

            fx, fy, cx, cy = (float(v) for v in resolve_intrinsics(p.fx[i], p.fy[i], p.cx[i], p.cy[i], p.hfov[i],
                                                                    p.vfov[i], p.width[i], p.height[i], *size))
            pose = dict(x=p.x[i], y=p.y[i], cam_z=p.alt[i], roll=p.roll[i],  # asl (above_sea_level)
                        pitch=p.pitch[i], yaw=p.yaw[i], fx=fx, fy=fy, cx=cx, cy=cy)
            g = terrain_points(pose, *size, grid)[::16, ::16, :2].reshape(-1, 2)
            u, v = np.meshgrid(np.arange(0, size[0], 16) + 0.5, np.arange(0, size[1], 16) + 0.5)
            px = np.stack([u.ravel(), v.ravel()], -1)
            ok = np.isfinite(g).all(1)
            if ok.sum() < 8:
                continue
            h, _ = cv2.findHomography(g[ok] - g[ok].mean(0), px[ok], 0)
            q = cv2.perspectiveTransform((g[ok] - g[ok].mean(0))[None].astype(np.float64), h)[0]
            res.extend(np.hypot(*(q - px[ok]).T))
        out[name] = (float(np.median(res)), float(np.percentile(res, 95)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=80)
    ap.add_argument("--relief", type=float, default=None, help="metres (default 120; 60 with --world 2)")
    ap.add_argument("--world", choices=["1", "2"], default="1")
    ap.add_argument("--work", type=Path, default=None, help="keep the files here (default: a temporary folder)")
    args = ap.parse_args()
    v2 = args.world == "2"
    relief = args.relief if args.relief is not None else (60.0 if v2 else 120.0)
    with tempfile.TemporaryDirectory() as tmp:
        w = args.work or Path(tmp)
        w.mkdir(parents=True, exist_ok=True)
        world, dem, dsm, sat, poses, ds = (w / n for n in ("world.tif", "dem.tif", "dsm.tif", "sat.tif", "poses.csv",
                                                           "ds"))
        if v2:
            run("synth", "map", world, "--size", 2048, "--gsd", 0.5, "--world", 2, "--dsm-out", dsm, "--dem-out", dem,
                "--relief", relief, "--seed", 1, "--overwrite")
            run("synth", "ortho", world, sat, "--dem", dsm, "--sun", "160,50", "--overwrite")
        else:
            run("synth", "map", world, "--size", 2048, "--gsd", 0.5, "--dem-out", dem, "--relief", relief, "--overwrite")
        surface = dsm if v2 else dem
        run("synth", "poses", "--mosaic", world, "--n", args.poses, "--seed", 0, "--out", poses, "--alt", 100, 150,
            "--pitch", -90, -60, "--overwrite")
        above_sea_level(poses, dem)
        t_render = run("render", ds, "--mosaic", world, "--poses", poses, "--dem", surface, "--sun",
                       "random" if v2 else "none", "--overwrite")
        run("tile", sat if v2 else world, ds, "--zooms", "2-4", "--offset", 0, "--offset", 128, "--overwrite")
        run("pair", ds, "--poses", poses, "--dem", dem, "--test-fraction", 1, "--overwrite")
        emb = oracle_embeddings(ds, w / "oracle")
        label = "the DSM" if v2 else "the DEM"
        for name, extra in (("homography (flat ground)", []), (f"PnP on {label} (--dem)", ["--dem", surface])):
            loc = w / ("loc-pnp" if extra else "loc-flat")
            t = run("localize", ds, "--embeddings", emb, "--out", loc, "--queries-from", "all", "--query-location",
                    "camera", "--top-k", 3, "--overwrite", *extra)
            print(f"{name}: {summary(loc)}; {t:.1f} s")
        print(f"render {args.poses} views on {label}: {t_render:.1f} s")
        if v2:
            for name, (med, p95) in parallax(world, {"DSM": dsm, "DEM": dem}, poses).items():
                print(f"parallax of the views (100-150 m up) against their best homography, on the {name}: median "
                      f"{med:.2f} px, 95th percentile {p95:.2f} px (512 x 384 views)")


if __name__ == "__main__":
    main()
