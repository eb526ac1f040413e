"""`gtauav localize`: views rendered at known poses come back to those poses; wrong tiles are refused.

The references are independent of the matching code: a view's true position
is the pose it was rendered from (the point under the camera, or for a nadir
view also the footprint centre), and which tile a view is matched against is
chosen here from the tile bounds.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from gtauav_build.geo.camera import Intrinsics, intrinsics_from_fov
from gtauav_build.geo.footprint import footprints
from gtauav_build.matching.estimate import QueryCamera, apply, locate, nadir_pixel, tile_to_ground
from gtauav_build.matching.match import Detector, MatchOptions, fit
from gtauav_build.synth.mosaic import write_mosaic
from gtauav_build.synth.render import Texture, render_view
from gtauav_build.synth.style import apply_style
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke

W, H, HFOV, VFOV = 320, 240, 60.0, 46.8
ORIGIN = (500000.0, 4500000.0)  # write_mosaic's north-west corner


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("loc")
    mosaic = write_mosaic(tmp / "world.tif", size=1024, gsd=0.5, seed=5)
    ds = tmp / "ds"
    r = invoke("-q", "tile", mosaic, ds, "--zooms", "1-2", "--tile-size", "256", "--offset", "0", "--offset", "128")
    assert r.exit_code == 0, r.output
    with open_mosaic(mosaic) as m:
        tex = Texture.from_mosaic(m)
    tiles = pq.read_table(ds / "tiles.parquet").to_pylist()
    return {"mosaic": mosaic, "ds": ds, "tex": tex, "tiles": tiles, "tmp": tmp}


def _view(tex, x, y, alt, roll, pitch, yaw, seed=0):
    fx, fy, cx, cy = intrinsics_from_fov(HFOV, VFOV, W, H)
    pose = dict(x=x, y=y, alt=alt, roll=roll, pitch=pitch, yaw=yaw, fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy))
    img = apply_style(render_view(tex, pose, W, H), "mild", seed)
    fp = footprints([x], [y], [alt], [roll], [pitch], [yaw], Intrinsics(fx, fy, cx, cy, W, H), max_range=1e6)
    c = fp.corners[0]
    area = 0.5 * abs(float(np.dot(c[:, 0], np.roll(c[:, 1], -1)) - np.dot(np.roll(c[:, 0], -1), c[:, 1])))
    cam = QueryCamera(W, H, float(fx), float(fy), float(cx), float(cy), roll, pitch, yaw, area)
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cam, fp.location[0]


def _nearest_tile(tiles, xy, zoom):
    """The tile of ``zoom`` whose centre is nearest ``xy`` (chosen from the bounds, not by any matching)."""
    cands = [t for t in tiles if t["zoom"] == zoom]
    return min(cands, key=lambda t: math.hypot(t["center_x"] - xy[0], t["center_y"] - xy[1]))


def _match(world, gray, cam, tile, where):
    det = Detector(MatchOptions(matcher="sift"))  # fit() on unwarped, turned views: a rotation-invariant matcher
    tgray = cv2.imread(str(world["ds"] / tile["path"]), cv2.IMREAD_GRAYSCALE)
    m = fit(det, det.detect(gray), det.detect(tgray))
    if m.transform is None:
        return m, None
    bounds = (tile["minx"], tile["miny"], tile["maxx"], tile["maxy"])
    return m, locate(m.transform, bounds, tgray.shape, gray.shape, cam, where, 2.0)


@pytest.mark.parametrize("yaw", [0.0, 37.0, -120.0])
def test_nadir_view_localizes_within_a_metre(world, yaw):
    x, y = ORIGIN[0] + 201.3, ORIGIN[1] - 263.9
    gray, cam, _ = _view(world["tex"], x, y, 110.0, 0.0, -90.0, yaw)
    tile = _nearest_tile(world["tiles"], (x, y), 2)
    for where in ("footprint", "camera"):  # at nadir both are the point under the camera
        m, est = _match(world, gray, cam, tile, where)
        assert est is not None and est.xy is not None, m.reason or est.reason
        assert math.hypot(est.xy[0] - x, est.xy[1] - y) < 1.0, (where, est.xy, (x, y), m.inliers)


@pytest.mark.parametrize("pitch,roll,yaw", [(-70.0, 0.0, 0.0), (-70.0, 0.0, 130.0), (-110.0, 0.0, 45.0), (-90.0, 20.0, -60.0)])
def test_oblique_view_localizes_within_three_metres(world, pitch, roll, yaw):
    x, y = ORIGIN[0] + 260.0, ORIGIN[1] - 240.0
    gray, cam, loc = _view(world["tex"], x, y, 120.0, roll, pitch, yaw, seed=1)
    tile = _nearest_tile(world["tiles"], loc, 2)
    m, est = _match(world, gray, cam, tile, "camera")
    assert est is not None and est.xy is not None, m.reason or est.reason
    assert math.hypot(est.xy[0] - x, est.xy[1] - y) < 3.0, (est.xy, (x, y), m.inliers)
    # the footprint centre against the camera model's own corners (tests/test_camera.py checks that model)
    m, est = _match(world, gray, cam, tile, "footprint")
    assert est is not None and est.xy is not None, m.reason or est.reason
    assert math.hypot(est.xy[0] - loc[0], est.xy[1] - loc[1]) < 3.0


def test_wrong_tiles_are_refused_not_misplaced(world):
    x, y = ORIGIN[0] + 201.3, ORIGIN[1] - 263.9
    gray, cam, _ = _view(world["tex"], x, y, 110.0, 0.0, -90.0, 15.0)
    far = [t for t in world["tiles"] if t["zoom"] == 2 and
           (t["maxx"] < x - 90 or t["minx"] > x + 90 or t["maxy"] < y - 90 or t["miny"] > y + 90)]
    assert len(far) >= 6
    for tile in far:
        m, est = _match(world, gray, cam, tile, "footprint")
        assert est is None or est.xy is None, (tile["tile_id"], m.inliers, est.xy)


def test_geometry_hand_worked():
    # a 256 px tile over [1000, 1100] x [2000, 2100]: pixel edges land on the bounds
    a = tile_to_ground((1000.0, 2000.0, 1100.0, 2100.0), (256, 256))
    pts, _ = apply(a, np.array([[-0.5, -0.5], [255.5, 255.5], [127.5, 127.5]]))
    assert np.allclose(pts, [[1000, 2100], [1100, 2000], [1050, 2050]])
    # straight down: the principal point; 20 degrees up from nadir: tan(20) focal lengths below it
    assert np.allclose(nadir_pixel(0, -90, 33, 500, 500, 320, 240), [320, 240])
    assert np.allclose(nadir_pixel(0, -70, 0, 500, 400, 320, 240), [320, 240 + 400 * math.tan(math.radians(20))])
    # banked right (roll +), looking down: the ground below is on the image's right (docs/conventions.md)
    assert nadir_pixel(10, -90, 0, 500, 500, 320, 240)[0] > 320
    assert nadir_pixel(0, 0, 0, 500, 500, 320, 240) is None  # level camera: the nadir is not in front


def test_errors_across_maps_are_geodesic():
    from pyproj import CRS, Transformer

    from gtauav_build.geo.crs import ground_distance

    z49, z50 = CRS.from_epsg(32649).to_wkt(), CRS.from_epsg(32650).to_wkt()
    lon, lat = 114.0, 30.0  # on the zone boundary: both zones are valid there
    p49 = Transformer.from_crs(4326, 32649, always_xy=True).transform(lon, lat)
    p50 = Transformer.from_crs(4326, 32650, always_xy=True).transform(lon, lat)
    crs = {"a": z49, "b": z50}
    est = np.array([p49, p49])
    true = np.array([p50, [p50[0], p50[1] + 100.0]])
    err = ground_distance(est, np.array(["a", "a"], dtype=object), true, np.array(["b", "b"], dtype=object), crs)
    assert err[0] < 0.01 and err[1] == pytest.approx(100.0, abs=0.5)


@pytest.fixture(scope="module")
def paired(world):
    from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses

    poses = world["tmp"] / "poses.csv"
    bounds = (ORIGIN[0], ORIGIN[1] - 512, ORIGIN[0] + 512, ORIGIN[1])
    write_poses(poses, sample_poses(bounds, 60, seed=4, ranges=PoseRanges(alt=(100, 150), width=W, height=H)))
    ds = world["ds"]
    assert invoke("-q", "render", ds, "--mosaic", world["mosaic"], "--poses", poses).exit_code == 0
    r = invoke("-q", "pair", ds, "--poses", poses, "--split", "same-area", "--test-fraction", "0.5")
    assert r.exit_code == 0, r.output
    return ds


def _embeddings(ds, folder, pick):
    """Gallery: random unit vectors; a query's vector is that of the tile ``pick(query, tiles)`` returns."""
    q = pq.read_table(ds / "queries.parquet").to_pylist()
    t = pq.read_table(ds / "tiles.parquet").to_pylist()
    rng = np.random.default_rng(0)
    ge = rng.standard_normal((len(t), 64)).astype(np.float32)
    ge /= np.linalg.norm(ge, axis=1, keepdims=True)
    qe = np.stack([ge[pick(r, t)] for r in q])
    folder.mkdir(exist_ok=True)
    np.save(folder / "queries.npy", qe)
    np.save(folder / "gallery.npy", ge)
    return folder


def _best_positive(ds):
    best = {}
    for p in pq.read_table(ds / "pairs.parquet").to_pylist():
        if p["label"] == "positive" and p["iou"] > best.get(p["query_id"], (0, ""))[0]:
            best[p["query_id"]] = (p["iou"], p["tile_id"])
    return best


def test_localize_cli_refines_an_oracle_ranking(paired, tmp_path):
    best = _best_positive(paired)
    tiles = pq.read_table(paired / "tiles.parquet").column("tile_id").to_pylist()
    emb = _embeddings(paired, tmp_path / "emb", lambda q, t: tiles.index(best[q["query_id"]][1]) if q["query_id"] in best else 0)
    out = tmp_path / "loc"
    r = invoke("-q", "localize", paired, "--embeddings", emb, "--out", out, "--top-k", "3", "--workers", "2",
               "--queries", "with-positive")
    assert r.exit_code == 0, r.output
    res = json.loads((out / "metrics.json").read_text())
    rows = pq.read_table(out / "localized.parquet").to_pylist()
    queries = {q["query_id"]: q for q in pq.read_table(paired / "queries.parquet").to_pylist()}
    tile_rows = {t["tile_id"]: t for t in pq.read_table(paired / "tiles.parquet").to_pylist()}
    assert len(rows) == res["queries"] == len([k for k, q in queries.items() if q["split"] == "test" and k in best])
    for row in rows:  # truth is the query's footprint centre, as eval measures it
        q = queries[row["query_id"]]
        assert (row["true_x"], row["true_y"]) == (q["loc_x"], q["loc_y"])
        assert row["error_m"] == pytest.approx(math.hypot(row["x"] - q["loc_x"], row["y"] - q["loc_y"]))
        if not row["localized"]:  # fallback: the top-1 tile centre, flagged, with a reason
            t = tile_rows[row["tile_id"]]
            assert row["fallback"] and row["reason"] and (row["x"], row["y"]) == (t["center_x"], t["center_y"])
    ok = [r for r in rows if r["localized"]]
    assert len(ok) >= 0.8 * len(rows)
    errors = np.array([r["error_m"] for r in ok])
    assert np.median(errors) < 2.0 and errors.max() < 10.0
    assert res["dis@1_m"]["refined"] == pytest.approx(np.mean([r["error_m"] for r in rows]))
    assert res["dis@1_m"]["retrieval"] == pytest.approx(np.mean([r["retrieval_error_m"] for r in rows]))
    assert res["dis@1_m"]["refined"] < res["dis@1_m"]["retrieval"] / 3
    lon, lat = rows[0]["lon"], rows[0]["lat"]  # EPSG:32633 near (500 km E, 4500 km N): about 15 E, 40.6 N
    assert 14.9 < lon < 15.1 and 40.5 < lat < 40.7
    assert "Refined against retrieval-only" in (out / "report.md").read_text()
    assert (out / "plots" / "error_cdf.png").read_bytes()[:4] == b"\x89PNG"
    # the picture of one localized query and one fallback, and an unknown query
    pic = tmp_path / "q.png"
    r = invoke("-q", "show", "localization", paired, ok[0]["query_id"], "--localized", out, "--out", pic)
    assert r.exit_code == 0, r.output
    assert cv2.imread(str(pic)).shape[0] > 480
    r = invoke("-q", "show", "localization", paired, "nope", "--localized", out, "--out", pic)
    assert r.exit_code != 0 and "no query 'nope'" in r.output
    # a finished report is not replaced without --overwrite
    r = invoke("-q", "localize", paired, "--embeddings", emb, "--out", out)
    assert r.exit_code == 1 and "--overwrite" in r.output
    # by default every query of the split gets a row and an error, a positive in the gallery or not
    r = invoke("-q", "localize", paired, "--embeddings", emb, "--out", tmp_path / "every", "--top-k", "1")
    assert r.exit_code == 0, r.output
    every = pq.read_table(tmp_path / "every" / "localized.parquet").to_pylist()
    test_ids = {k for k, q in queries.items() if q["split"] == "test"}
    assert {x["query_id"] for x in every} == test_ids and len(test_ids - set(best)) > 0
    assert all(np.isfinite(x["error_m"]) for x in every)
    res = json.loads((tmp_path / "every" / "metrics.json").read_text())
    assert res["queries_without_positive"] == len(test_ids - set(best)) and res["settings"]["queries"] == "all"


def test_a_ranking_of_far_tiles_is_not_localized(paired, tmp_path):
    def farthest(q, t):  # a tile of the finest level whose bounds stay 150 m clear of the footprint
        d = [math.hypot(x["center_x"] - q["loc_x"], x["center_y"] - q["loc_y"]) if x["zoom"] == 2 else -1 for x in t]
        return int(np.argmax(d))

    emb = _embeddings(paired, tmp_path / "emb", farthest)
    out = tmp_path / "loc"
    # SIFT's ratio test refuses the first world's repeated grid of blocks; XFeat's mutual nearest neighbours place
    # 4 of these 30 views on a far tile that repeats theirs (docs/localization.md)
    r = invoke("-q", "localize", paired, "--embeddings", emb, "--out", out, "--top-k", "1", "--workers", "1",
               "--matcher", "sift")
    assert r.exit_code == 0, r.output
    rows = pq.read_table(out / "localized.parquet").to_pylist()
    assert rows and not any(r["localized"] for r in rows)
    assert all(r["fallback"] and r["reason"].startswith("no top-K tile matched") for r in rows)
    res = json.loads((out / "metrics.json").read_text())
    assert res["not_localized_reasons"] == {"no tile matched": len(rows)}
    assert f"{len(rows)} queries: no tile matched" in (out / "report.md").read_text()


def test_bad_input_is_a_reason_per_query(paired, tmp_path):
    import shutil

    best = _best_positive(paired)
    tiles = pq.read_table(paired / "tiles.parquet").column("tile_id").to_pylist()
    emb = _embeddings(paired, tmp_path / "emb", lambda q, t: tiles.index(best[q["query_id"]][1]) if q["query_id"] in best else 0)
    copy = tmp_path / "ds"
    shutil.copytree(paired, copy)
    tests = [q for q in pq.read_table(copy / "queries.parquet").to_pylist() if q["split"] == "test" and q["query_id"] in best]
    (copy / "drone" / "images" / tests[0]["image"]).unlink()
    (copy / "drone" / "images" / tests[1]["image"]).write_bytes(b"not a png")
    blank = np.full((H, W, 3), 128, np.uint8)  # no texture at all
    cv2.imwrite(str(copy / "drone" / "images" / tests[2]["image"]), blank)
    out = tmp_path / "loc"
    r = invoke("-q", "localize", copy, "--embeddings", emb, "--out", out, "--top-k", "100000", "--workers", "1",
               "--matcher", "sift")  # the quick matcher: a blank view has no features for any of them
    assert r.exit_code == 0, r.output
    rows = {x["query_id"]: x for x in pq.read_table(out / "localized.parquet").to_pylist()}
    assert "does not exist" in rows[tests[0]["query_id"]]["reason"]
    assert "not a readable image" in rows[tests[1]["query_id"]]["reason"]
    assert "too little texture" in rows[tests[2]["query_id"]]["reason"]
    res = json.loads((out / "metrics.json").read_text())
    kinds = res["not_localized_reasons"]
    assert kinds["drone image missing"] == 1 and kinds["drone image unreadable"] == 1 and kinds["too little texture"] >= 1
    assert res["settings"]["top_k"] == len(tiles) and "larger than the gallery" in res["notes"][0]


def test_ground_pixel_and_scaled_coordinates_by_hand():
    from gtauav_build.matching.match import file_to_scaled

    # nadir, 100 m up, f = 2000 px: 5 cm a pixel; 30 degrees off nadir the slant range is 100 / cos 30 and the
    # along-track pixel 1 / cos 30 longer still: the geometric mean is r / (f sqrt(cos 30))
    nadir = QueryCamera(4000, 2250, 2000.0, 2000.0, 2000.0, 1125.0, 0.0, -90.0, 0.0, float("nan"), 100.0)
    assert nadir.ground_pixel() == pytest.approx(0.05)
    tilted = QueryCamera(4000, 2250, 2000.0, 2000.0, 2000.0, 1125.0, 0.0, -60.0, 0.0, float("nan"), 100.0)
    c30 = math.cos(math.radians(30))
    assert tilted.ground_pixel() == pytest.approx(100 / c30 / (2000 * math.sqrt(c30)))
    # no altitude: from the footprint area (W x L = 200 m x 112.5 m over 4000 x 2250 px: 5 cm)
    area_only = QueryCamera(4000, 2250, float("nan"), float("nan"), float("nan"), float("nan"), 0.0, -90.0, 0.0,
                            200.0 * 112.5)
    assert area_only.ground_pixel() == pytest.approx(0.05)
    # a 4000 x 2250 photo shrunk to 400 x 225: its outer pixel edges land on the copy's outer edges
    m = file_to_scaled((4000, 2250), (225, 400))
    pts, _ = apply(m, np.array([[-0.5, -0.5], [3999.5, 2249.5], [1999.5, 1124.5]]))
    assert np.allclose(pts, [[-0.5, -0.5], [399.5, 224.5], [199.5, 112]])


def _homography_4pt(src, dst):
    """The 3 x 3 taking 4 points to 4 points, by the 8 x 8 linear system (float64; h33 = 1)."""
    a, b = [], []
    for (x, y), (u, v) in zip(src, dst):
        a += [[x, y, 1, 0, 0, 0, -u * x, -u * y], [0, 0, 0, x, y, 1, -v * x, -v * y]]
        b += [u, v]
    return np.append(np.linalg.solve(np.array(a), np.array(b)), 1.0).reshape(3, 3)


@pytest.mark.parametrize("x,y,alt,roll,pitch,yaw", [(0.0, 0.0, 100.0, 0.0, -90.0, 0.0),
                                                   (1000.0, 2000.0, 100.0, 5.0, -70.0, 40.0),
                                                   (500123.4, 4499876.5, 120.0, -8.0, -100.0, 300.0),
                                                   (500000.0, 4500000.0, 80.0, 0.0, -90.0, 221.0)])
def test_attitude_from_the_ground_map_of_a_known_pose(x, y, alt, roll, pitch, yaw):
    """The camera model's own footprint corners (tests/test_camera.py checks them against closed forms) give
    the image -> ground map; decomposing it returns the pose, at UTM magnitudes too."""
    from gtauav_build.matching.estimate import attitude_from

    w, h, f = 400, 300, 350.0
    fp = footprints([x], [y], [alt], [roll], [pitch], [yaw], Intrinsics(f, f, w / 2, h / 2, w, h), max_range=1e6)
    g = _homography_4pt([(0, 0), (w, 0), (w, h), (0, h)], fp.corners[0])
    cam = QueryCamera(w, h, f, f, w / 2, h / 2, math.nan, math.nan, math.nan, math.nan)
    att = attitude_from(g, cam)
    assert abs((att.heading - yaw + 180) % 360 - 180) < 1e-4
    assert att.roll == pytest.approx(roll, abs=1e-4) and att.pitch == pytest.approx(pitch, abs=1e-4)
    assert np.allclose(att.position, [x, y, alt], atol=1e-3)
    # without intrinsics, only the heading: the ground direction of the image's upward axis at its centre
    if pitch == -90.0 and roll == 0.0:
        bare = attitude_from(g, QueryCamera(w, h, *[math.nan] * 8))
        assert abs((bare.heading - yaw + 180) % 360 - 180) < 1e-6 and bare.position is None
