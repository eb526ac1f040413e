"""localize --dem: the camera pose from matches lifted onto the terrain (matching/pnp.py), against the pose the
correspondences were made from (OpenCV's projection is independent of our ray casting)."""

import numpy as np
import pytest

from gtauav_build.geo.camera import intrinsics_from_fov, pixel_rays, rotation
from gtauav_build.geo.terrain import GridTerrain, cast_rays
from gtauav_build.matching.estimate import angles_of, apply, edges_to_file, tile_to_ground
from gtauav_build.matching.pnp import footprint_centre, solve_pose

X0, Y0 = 500000.0, 4500000.0


def hills() -> GridTerrain:
    xs = np.arange(0.0, 1000.0, 2.0) + 1.0
    x, y = np.meshgrid(xs, -xs)
    z = 300 + 40 * np.sin(x / 90.0) * np.cos(y / 120.0) + 0.05 * x
    return GridTerrain(z, X0, Y0, 2.0, 2.0, res=2.0)


def correspondences(terrain, pose, size, photo_shape, tile_bounds, tile_shape, n, outliers, seed):
    rng = np.random.default_rng(seed)
    w, h = size
    fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(62.0, 48.0, w, h))
    u, v = rng.uniform(0, w, n), rng.uniform(0, h, n)
    r = rotation([pose["roll"]], [pose["pitch"]], [pose["yaw"]])[0]
    d = pixel_rays(u, v, fx, fy, cx, cy) @ r.T
    hits = cast_rays(np.broadcast_to([pose["x"], pose["y"], pose["z"]], d.shape), d, terrain, 1e5)
    assert hits.ok.all()
    src, _ = apply(edges_to_file((w, h), photo_shape), np.c_[u, v])
    dst, _ = apply(np.linalg.inv(tile_to_ground(tile_bounds, tile_shape)), hits.xy)
    bad = rng.uniform(size=n) < outliers
    dst[bad] = rng.uniform(0, tile_shape[0], (bad.sum(), 2))
    src += rng.normal(0, 0.05, src.shape)  # a twentieth of a pixel of keypoint noise
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return src, dst, k


@pytest.mark.parametrize("roll, pitch, yaw", [(0.0, -90.0, 0.0), (3.0, -65.0, 140.0), (-4.0, -80.0, 300.0)])
def test_pnp_recovers_the_pose_the_matches_were_made_from(roll, pitch, yaw):
    terrain = hills()
    x, y = X0 + 480.0, Y0 - 520.0
    pose = dict(x=x, y=y, z=float(terrain.height(x, y)) + 160.0, roll=roll, pitch=pitch, yaw=yaw)
    bounds = (X0 + 200.0, Y0 - 800.0, X0 + 800.0, Y0 - 200.0)  # a 600 m tile of 512 px around the view
    src, dst, k = correspondences(terrain, pose, (640, 480), (960, 1280), bounds, (512, 512), 300, 0.3, 0)
    got = solve_pose(src, dst, bounds, (512, 512), (960, 1280), k, (640, 480), terrain, reproj_px=2.0,
                     min_inliers=12)
    assert got.reason is None and got.inliers >= 180
    assert np.linalg.norm(got.position - [pose["x"], pose["y"], pose["z"]]) < 0.5  # tile pixels are 1.2 m
    r, p, w = angles_of(got.rotation)
    assert abs(p - pitch) < 0.2 and (pitch == -90.0 or (abs(r - roll) < 0.2 and abs((w - yaw + 180) % 360 - 180) < 0.2))
    # the footprint's centre on the terrain, seen from the solved pose, against the true pose's
    true_r = rotation([roll], [pitch], [yaw])[0]
    from gtauav_build.matching.pnp import CameraPose

    want = footprint_centre(CameraPose(np.array([pose["x"], pose["y"], pose["z"]]), true_r), k, (640, 480), terrain)
    assert np.linalg.norm(footprint_centre(got, k, (640, 480), terrain) - want) < 1.0


def test_pnp_refuses_matches_that_are_noise():
    terrain = hills()
    rng = np.random.default_rng(1)
    bounds = (X0 + 200.0, Y0 - 800.0, X0 + 800.0, Y0 - 200.0)
    k = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    got = solve_pose(rng.uniform(0, 640, (200, 2)), rng.uniform(0, 512, (200, 2)), bounds, (512, 512), (480, 640), k,
                     (640, 480), terrain, reproj_px=2.0, min_inliers=40)
    assert got.position is None and "PnP" in got.reason


def test_localize_on_a_dem_solves_the_cameras_3d_pose(tmp_path):
    """End to end: views rendered on a hilly DEM, paired on it, ranked by an oracle (each query's IoU with every
    tile) and localized with --dem: PnP places the camera in 3D within 2.5 m of its pose with XFeat, 2 m with SIFT."""
    import json

    import pyarrow.parquet as pq

    from .conftest import invoke

    world, dem, poses, ds = tmp_path / "w.tif", tmp_path / "dem.tif", tmp_path / "p.csv", tmp_path / "ds"
    assert invoke("-q", "synth", "map", world, "--size", 768, "--gsd", 0.5, "--dem-out", dem, "--relief", 60).exit_code == 0
    assert invoke("-q", "synth", "poses", "--mosaic", world, "--n", 6, "--seed", 3, "--out", poses, "--alt", 70, 90,
                  "--pitch", -90, -70).exit_code == 0
    assert invoke("-q", "render", ds, "--mosaic", world, "--poses", poses, "--dem", dem, "--sun", "none").exit_code == 0
    assert invoke("-q", "tile", world, ds, "--zooms", "1-2").exit_code == 0
    assert invoke("-q", "pair", ds, "--poses", poses, "--dem", dem, "--test-fraction", 1).exit_code == 0
    tiles = pq.read_table(ds / "tiles.parquet").column("tile_id").to_pylist()
    queries = pq.read_table(ds / "queries.parquet").column("query_id").to_pylist()
    pairs = pq.read_table(ds / "pairs.parquet").to_pydict()
    emb = np.full((len(queries), len(tiles)), 1e-6, np.float32)
    for q, t, iou in zip(pairs["query_id"], pairs["tile_id"], pairs["iou"]):
        emb[queries.index(q), tiles.index(t)] = iou
    (tmp_path / "emb").mkdir()
    np.save(tmp_path / "emb" / "queries.npy", emb)
    np.save(tmp_path / "emb" / "gallery.npy", np.eye(len(tiles), dtype=np.float32))
    args = ["-q", "localize", ds, "--embeddings", tmp_path / "emb", "--queries-from", "all", "--query-location",
            "camera", "--top-k", 2, "--workers", 1]
    # XFeat (the default) on relief: its matches, placed by correlation, put every camera within 2.5 m (0.2-2.0 m)
    assert invoke(*args, "--out", tmp_path / "loc-xfeat", "--dem", dem).exit_code == 0
    t = pq.read_table(tmp_path / "loc-xfeat" / "localized.parquet").to_pydict()
    assert t["method"].count("pnp") >= 4
    assert all(e < 2.5 for m, e in zip(t["method"], t["camera_error_m"]) if m == "pnp"), t["camera_error_m"]
    # SIFT's sub-pixel keypoints: within 2 m (0.1-0.8 m)
    args += ["--matcher", "sift"]
    assert invoke(*args, "--out", tmp_path / "loc", "--dem", dem).exit_code == 0
    t = pq.read_table(tmp_path / "loc" / "localized.parquet").to_pydict()
    pnp = [m == "pnp" for m in t["method"]]
    assert sum(pnp) >= 4
    truth = pq.read_table(ds / "queries.parquet", columns=["cam_z"]).column("cam_z").to_pylist()
    for solved, z, want, err in zip(pnp, t["camera_z"], truth, t["camera_error_m"]):
        if solved:
            assert err < 2.0 and abs(z - want) < 2.0
    metrics = json.loads((tmp_path / "loc" / "metrics.json").read_text())
    assert metrics["camera"]["pnp_solved"] == sum(pnp) and metrics["camera"]["pnp"]["within_2m"] == 1.0
