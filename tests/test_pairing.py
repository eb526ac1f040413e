"""IoU and pairing against brute-force shapely references; poses, rejects, splits, tables."""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from gtauav_build.geo.camera import Intrinsics, intrinsics_from_fov
from gtauav_build.geo.footprint import footprints
from gtauav_build.pairing.iou import polygon_area, quad_box_intersection_area, quad_box_iou
from gtauav_build.pairing.pairs import pair_footprints
from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
from gtauav_build.tiles.pyramid import TileOptions, build_pyramid
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke, smooth_rgb, write_geotiff


def random_footprints(n, seed, extent=1000.0, alt=(30, 300)):
    rng = np.random.default_rng(seed)
    fx, fy, cx, cy = intrinsics_from_fov(60.0, 46.8, 512, 384)
    f = footprints(rng.uniform(0, extent, n), rng.uniform(0, extent, n), rng.uniform(*alt, n),
                   rng.uniform(-10, 10, n), rng.uniform(-100, -80, n), rng.uniform(-180, 180, n),
                   Intrinsics(fx, fy, cx, cy, 512, 384), 1e6)
    return f.corners


def test_iou_matches_shapely_on_random_footprints():
    quads = random_footprints(3000, seed=1)
    rng = np.random.default_rng(2)
    lo = rng.uniform(-100, 1000, (3000, 2))
    side = rng.uniform(10, 400, (3000, 1))
    boxes = np.concatenate([lo, lo + side], 1)
    # make sure many pairs overlap: centre a third of the boxes on the footprints
    c = quads[:1000].mean(1)
    boxes[:1000] = np.concatenate([c - side[:1000] / 2, c + side[:1000] / 2], 1)
    polys = shapely.polygons(np.concatenate([quads, quads[:, :1]], 1))
    bx = shapely.box(*boxes.T)
    inter = shapely.area(shapely.intersection(polys, bx))
    ref = inter / (shapely.area(polys) + shapely.area(bx) - inter)
    got = quad_box_iou(quads, np.abs(polygon_area(quads)), boxes)
    assert (ref > 0).sum() > 1000
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def test_intersection_hand_worked_cases():
    square = np.array([[[0, 0], [2, 0], [2, 2], [0, 2]]], float)
    assert quad_box_intersection_area(square, np.array([[1, 1, 3, 3.0]]))[0] == pytest.approx(1.0)
    assert quad_box_intersection_area(square[:, ::-1], np.array([[1, 1, 3, 3.0]]))[0] == pytest.approx(1.0)  # clockwise
    assert quad_box_intersection_area(square, np.array([[2, 0, 3, 2.0]]))[0] == 0.0  # touching edge
    assert quad_box_intersection_area(square, np.array([[-1, -1, 3, 3.0]]))[0] == pytest.approx(4.0)  # contained
    diamond = np.array([[[1, 0], [2, 1], [1, 2], [0, 1]]], float)  # area 2
    assert quad_box_intersection_area(diamond, np.array([[0, 0, 2, 2.0]]))[0] == pytest.approx(2.0)
    assert quad_box_intersection_area(diamond, np.array([[0, 0, 1, 1.0]]))[0] == pytest.approx(0.5)


def _exact_clip_area(quad, box):
    """Exact area of a convex polygon clipped to a box: Sutherland-Hodgman and the shoelace in rationals."""
    from fractions import Fraction as F

    pts = [(F(x), F(y)) for x, y in quad]
    x0, y0, x1, y1 = (F(v) for v in box)
    for axis, bound, keep_above in ((0, x0, True), (0, x1, False), (1, y0, True), (1, y1, False)):
        inside = (lambda p: p[axis] >= bound) if keep_above else (lambda p: p[axis] <= bound)
        out = []
        for i, cur in enumerate(pts):
            prev = pts[i - 1]
            if inside(cur) != inside(prev):  # the edge crosses the line: add the crossing point
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            if inside(cur):
                out.append(cur)
        pts = out
        if not pts:
            return F(0)
    return abs(sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(pts, pts[1:] + pts[:1]))) / 2


def test_iou_is_exact_at_utm_magnitudes():
    from fractions import Fraction as F

    quads = random_footprints(150, seed=7, extent=2000.0) + [612345.678, 2712345.678]
    rng = np.random.default_rng(8)
    c = quads.mean(1) + rng.uniform(-80, 80, (150, 2))
    side = rng.uniform(50, 300, (150, 1))
    boxes = np.concatenate([c - side / 2, c + side / 2], 1)
    got = quad_box_iou(quads, np.abs(polygon_area(quads)), boxes)
    for q, b, g in zip(quads, boxes, got):
        inter = _exact_clip_area(q, b)
        area = abs(sum(F(x0) * F(y1) - F(x1) * F(y0) for (x0, y0), (x1, y1) in zip(q, np.roll(q, -1, 0)))) / 2
        exact = inter / (area + (F(b[2]) - F(b[0])) * (F(b[3]) - F(b[1])) - inter)
        assert abs(g - float(exact)) < 1e-12, (g, float(exact))
    assert (got > 0.1).sum() > 50


@settings(max_examples=200, deadline=None)
@given(a=st.floats(1, 50), b=st.floats(1, 50), h=st.floats(1, 50), th=st.floats(0, 6.3),
       cx=st.floats(-50, 50), cy=st.floats(-50, 50), x0=st.floats(-60, 60), y0=st.floats(-60, 60), s=st.floats(0.5, 120))
def test_iou_property_against_shapely(a, b, h, th, cx, cy, x0, y0, s):
    pts = np.array([[-a, -h], [a, -h], [b, h], [-b, h]])
    r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    quad = (pts @ r.T + [cx, cy])[None]
    box = np.array([[x0, y0, x0 + s, y0 + s]])
    ref = shapely.Polygon(quad[0]).intersection(shapely.box(*box[0])).area
    assert quad_box_intersection_area(quad, box)[0] == pytest.approx(ref, rel=1e-9, abs=1e-9)


@pytest.fixture(scope="module")
def tiled_once(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiled")
    src = write_geotiff(root / "m.tif", smooth_rgb(512, 512), x0=1000.0, y0=5000.0, res=(2.0, 2.0))
    with open_mosaic(src) as m:
        build_pyramid(m, root / "ds", TileOptions(zooms=[1, 2, 3, 4], tile_size=64, offsets=[0, 32]))
    return root / "ds"


@pytest.fixture
def tiled(tiled_once, tmp_path):
    """A tiled dataset of its own for each test (a copy: tiling once for the module)."""
    return Path(shutil.copytree(tiled_once, tmp_path / "ds"))


def brute_force_pairs(ds, corners, semi):
    tiles = pq.read_table(ds / "tiles.parquet").to_pylist()
    out = {}
    for qi, c in enumerate(corners):
        poly = shapely.Polygon(c)
        for t in tiles:
            box = shapely.box(t["minx"], t["miny"], t["maxx"], t["maxy"])
            inter = poly.intersection(box).area
            iou = inter / (poly.area + box.area - inter)
            if iou > semi:
                out[(qi, t["tile_id"])] = iou
    return out


def test_pairs_equal_brute_force_reference(tiled):
    from gtauav_build.pairing.build import load_tile_index

    index, _, table = load_tile_index(tiled)
    rng = np.random.default_rng(7)
    n = 120
    fx, fy, cx, cy = intrinsics_from_fov(60.0, 46.8, 512, 384)
    f = footprints(rng.uniform(900, 2100, n), rng.uniform(3900, 5100, n), rng.uniform(40, 500, n),
                   rng.uniform(-10, 10, n), rng.uniform(-100, -80, n), rng.uniform(-180, 180, n),
                   Intrinsics(fx, fy, cx, cy, 512, 384), 1e6)
    corners = f.corners
    areas = np.abs(polygon_area(corners))
    got = pair_footprints(corners, areas, index, 0.14)
    ids = table.column("tile_id").to_pylist()
    got_map = {(int(q), ids[t]): v for q, t, v in zip(got.query, got.tile, got.iou)}
    ref = brute_force_pairs(tiled, corners, 0.14)
    assert len(ref) > 100
    assert set(got_map) == set(ref)
    for k, v in ref.items():
        assert got_map[k] == pytest.approx(v, abs=1e-9)


def poses_file(tmp_path, rows, name="poses.csv"):
    import pyarrow as pa
    from pyarrow import csv

    cols = {k: [r.get(k) for r in rows] for k in rows[0]}
    path = tmp_path / name
    csv.write_csv(pa.table(cols), path)
    return path


def good_row(i, **kw):
    row = {"image": f"img{i:03d}.png", "x": 1400.0 + 20 * (i % 10), "y": 4500.0 + 20 * (i // 10), "alt": 150.0,
           "roll": 0.0, "pitch": -90.0, "yaw": 10.0 * i, "hfov": 60.0, "vfov": 46.8, "width": 512, "height": 384}
    row.update(kw)
    return row


def test_bad_rows_are_refused_with_reasons(tiled, tmp_path):
    rows = [good_row(i) for i in range(30)]
    rows[1]["alt"] = float("nan")
    rows[2]["alt"] = -5.0
    rows[3]["pitch"] = 120.0
    rows[4]["x"] = 99999.0
    rows[5]["image"] = "img000.png"
    rows[6]["pitch"] = -5.0  # the top edge looks above the horizon
    rows[7]["roll"] = float("nan")
    path = poses_file(tmp_path, rows)
    r = invoke("-q", "pair", tiled, "--poses", path)
    assert r.exit_code == 0, r.output
    rej = {row["row"]: row for row in pq.read_table(tiled / "rejects.parquet").to_pylist()}
    assert sorted(rej) == [2, 3, 4, 5, 6, 7, 8]
    assert "alt NaN" in rej[2]["reason"]
    assert "alt -5" in rej[3]["reason"]
    assert "pitch 120 is outside" in rej[4]["reason"]
    assert "outside the mosaic" in rej[5]["reason"]
    assert "duplicate image name 'img000.png' (first at row 1)" in rej[6]["reason"]
    assert "horizon" in rej[7]["reason"]
    assert "roll NaN" in rej[8]["reason"]
    q = pq.read_table(tiled / "queries.parquet")
    assert q.num_rows == 23
    assert set(q.column("row").to_pylist()).isdisjoint(rej)


def test_strict_fails_and_writes_nothing(tiled, tmp_path):
    rows = [good_row(i) for i in range(10)]
    rows[3]["alt"] = float("nan")
    r = invoke("-q", "pair", tiled, "--poses", poses_file(tmp_path, rows), "--strict")
    assert r.exit_code == 1
    assert "row 4" in r.output and "alt NaN" in r.output
    assert not (tiled / "pairs.parquet").exists() and not (tiled / "queries.parquet").exists()


@pytest.mark.parametrize("drop,needle", [("alt", "alt"), ("hfov", "--hfov"), ("x", "x, y"), ("width", "--width")])
def test_missing_column_is_fatal_and_named(tiled, tmp_path, drop, needle):
    rows = [{k: v for k, v in good_row(i).items() if k != drop and not (drop == "x" and k == "y")} for i in range(5)]
    path = poses_file(tmp_path, rows)
    r = invoke("-q", "pair", tiled, "--poses", path)
    assert r.exit_code == 1
    assert needle in r.output and str(path) in r.output
    assert not (tiled / "pairs.parquet").exists()


def test_cli_defaults_fill_the_camera(tiled, tmp_path):
    rows = [{k: v for k, v in good_row(i).items() if k not in ("hfov", "vfov", "width", "height")} for i in range(10)]
    path = poses_file(tmp_path, rows)
    r = invoke("-q", "pair", tiled, "--poses", path, "--hfov", 60, "--vfov", 46.8, "--width", 512, "--height", 384)
    assert r.exit_code == 0, r.output
    q = pq.read_table(tiled / "queries.parquet").to_pylist()
    assert q[0]["hfov"] == 60 and q[0]["width"] == 512
    # nadir at 150 m: 2 * 150 * tan(30) by 2 * 150 * tan(23.4)
    assert q[0]["footprint_area"] == pytest.approx(4 * 150**2 * np.tan(np.radians(30)) * np.tan(np.radians(23.4)))


def test_no_pair_at_all_is_an_error(tiled, tmp_path):
    rows = [good_row(i, alt=3000.0) for i in range(5)]  # footprints far larger than any tile (and the mosaic)
    r = invoke("-q", "pair", tiled, "--poses", poses_file(tmp_path, rows), "--min-in-map", "0")
    assert r.exit_code == 1 and "no footprint overlaps" in r.output


def sampled(tiled, tmp_path, n=300, seed=0):
    man = json.loads((tiled / "dataset.json").read_text())
    p = sample_poses(man["tiles"]["mosaic"]["bounds"], n, seed=seed, ranges=PoseRanges(alt=(60, 300)))
    path = tmp_path / f"poses{seed}.csv"
    write_poses(path, p)
    return path


def test_labels_thresholds_and_distance(tiled, tmp_path):
    assert invoke("-q", "pair", tiled, "--poses", sampled(tiled, tmp_path)).exit_code == 0
    pairs = pq.read_table(tiled / "pairs.parquet").to_pylist()
    q = {r["query_id"]: r for r in pq.read_table(tiled / "queries.parquet").to_pylist()}
    t = {r["tile_id"]: r for r in pq.read_table(tiled / "tiles.parquet").to_pylist()}
    assert {p["label"] for p in pairs} == {"positive", "semipositive"}
    for p in pairs:
        assert p["iou"] > 0.14
        assert (p["label"] == "positive") == (p["iou"] > 0.39)
        qq, tt = q[p["query_id"]], t[p["tile_id"]]
        assert p["distance"] == pytest.approx(np.hypot(qq["loc_x"] - tt["center_x"], qq["loc_y"] - tt["center_y"]))
        assert p["zoom"] == tt["zoom"]
    # the location is the mean of the four projected corners
    r = next(iter(q.values()))
    xs = [r[f"corner_{c}_x"] for c in ("tl", "tr", "br", "bl")]
    assert r["loc_x"] == pytest.approx(sum(xs) / 4)
    meta = json.loads(pq.read_schema(tiled / "queries.parquet").metadata[b"geo"])
    assert meta["primary_column"] == "footprint"


def test_same_area_split_is_seeded(tiled, tmp_path):
    poses = sampled(tiled, tmp_path)
    assert invoke("-q", "pair", tiled, "--poses", poses, "--seed", 3).exit_code == 0
    a = pq.read_table(tiled / "queries.parquet")
    pairs_a = pq.read_table(tiled / "pairs.parquet")
    split = a.column("split").to_pylist()
    assert split.count("test") == round(0.2 * len(split))
    assert invoke("-q", "pair", tiled, "--poses", poses, "--seed", 3).exit_code == 0
    assert pq.read_table(tiled / "queries.parquet").equals(a)
    assert pq.read_table(tiled / "pairs.parquet").equals(pairs_a)
    r = invoke("-q", "pair", tiled, "--poses", poses, "--seed", 4)
    assert r.exit_code == 1 and "--overwrite" in r.output
    assert invoke("-q", "pair", tiled, "--poses", poses, "--seed", 4, "--overwrite").exit_code == 0
    assert pq.read_table(tiled / "queries.parquet").column("split").to_pylist() != split


def test_cross_area_split_never_leaks_test_tiles_into_train(tiled, tmp_path):
    assert invoke("-q", "pair", tiled, "--poses", sampled(tiled, tmp_path), "--split", "cross-area").exit_code == 0
    q = {r["query_id"]: r for r in pq.read_table(tiled / "queries.parquet").to_pylist()}
    t = {r["tile_id"]: r for r in pq.read_table(tiled / "tiles.parquet").to_pylist()}
    mid = 1000.0 + 1024.0 / 2  # the mosaic is square: the east half is the test area
    for r in q.values():
        xs = [r[f"corner_{c}_x"] for c in ("tl", "tr", "br", "bl")]
        assert (min(xs) > mid) if r["split"] == "test" else (max(xs) < mid)
    rej = pq.read_table(tiled / "rejects.parquet").to_pylist()
    assert rej and all("straddles the cross-area boundary" in r["reason"] for r in rej)
    train_pairs = [p for p in pq.read_table(tiled / "pairs.parquet").to_pylist() if q[p["query_id"]]["split"] == "train"]
    assert train_pairs and all(t[p["tile_id"]]["center_x"] <= mid for p in train_pairs)


def test_cross_area_with_geojson_region(tiled, tmp_path):
    region = {"type": "FeatureCollection",
              "crs": {"type": "name", "properties": {"name": "EPSG:32633"}},
              "features": [{"type": "Feature", "properties": {},
                            "geometry": {"type": "Polygon",
                                         "coordinates": [[[1000, 4000], [1500, 4000], [1500, 4500], [1000, 4500],
                                                          [1000, 4000]]]}}]}
    path = tmp_path / "test.geojson"
    path.write_text(json.dumps(region))
    r = invoke("-q", "pair", tiled, "--poses", sampled(tiled, tmp_path), "--split", "cross-area", "--test-region", path)
    assert r.exit_code == 0, r.output
    region = shapely.box(1000, 4000, 1500, 4500)
    for row in pq.read_table(tiled / "queries.parquet").to_pylist():
        fp = shapely.Polygon([(row[f"corner_{c}_x"], row[f"corner_{c}_y"]) for c in ("tl", "tr", "br", "bl")])
        assert region.contains(fp) if row["split"] == "test" else not region.intersects(fp)


def test_lat_lon_positions_are_projected(tiled, tmp_path):
    from pyproj import Transformer

    tr = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True)
    rows = []
    for i in range(10):
        r = good_row(i)
        lon, lat = tr.transform(r.pop("x"), r.pop("y"))
        rows.append({**r, "lat": lat, "lon": lon})
    assert invoke("-q", "pair", tiled, "--poses", poses_file(tmp_path, rows)).exit_code == 0
    q = pq.read_table(tiled / "queries.parquet").to_pylist()
    assert q[0]["cam_x"] == pytest.approx(1400.0, abs=1e-6) and q[0]["cam_y"] == pytest.approx(4500.0, abs=1e-6)


def test_export_game4loc_entries(tiled, tmp_path):
    assert invoke("-q", "pair", tiled, "--poses", sampled(tiled, tmp_path), "--split", "cross-area").exit_code == 0
    r = invoke("-q", "export", "game4loc", tiled)
    assert r.exit_code == 0, r.output
    train = json.loads((tiled / "cross-area-drone2sate-train.json").read_text())
    test = json.loads((tiled / "cross-area-drone2sate-test.json").read_text())
    q = {r["image"]: r for r in pq.read_table(tiled / "queries.parquet").to_pylist()}
    pairs = pq.read_table(tiled / "pairs.parquet").to_pylist()
    with_pairs = {p["query_id"] for p in pairs}
    assert len(train) + len(test) == len(with_pairs)
    e = train[0]
    row = q[e["drone_img_name"]]
    # GTA-UAV map convention: metres east of the west edge, south of the north edge (mosaic NW = 1000, 5000)
    assert e["drone_loc_x_y"] == pytest.approx([row["loc_x"] - 1000.0, 5000.0 - row["loc_y"]])
    mine = sorted((p for p in pairs if p["query_id"] == row["query_id"]), key=lambda p: -p["iou"])
    assert e["pair_pos_semipos_sate_img_list"] == [p["tile_id"] + ".png" for p in mine]
    assert e["pair_pos_semipos_sate_weight_list"] == pytest.approx([p["iou"] for p in mine])
    assert e["pair_pos_sate_img_list"] == [p["tile_id"] + ".png" for p in mine if p["iou"] > 0.39]
    z, o, x, y = (int(v) for v in e["pair_pos_semipos_sate_img_list"][0][:-4].split("_"))
    gsd = 1024.0 / (64 * 2**z)
    assert e["pair_pos_semipos_sate_loc_x_y_list"][0] == pytest.approx([((x + 0.5) * 64 + o) * gsd, ((y + 0.5) * 64 + o) * gsd])
    assert e["drone_metadata"]["height"] == pytest.approx(row["alt"])
    for angle in ("roll", "pitch", "yaw"):  # our camera angles (docs/interop.md), under both of GTA's names
        assert e["drone_metadata"][f"drone_{angle}"] == e["drone_metadata"][f"cam_{angle}"] == pytest.approx(row[angle])
    assert invoke("-q", "export", "game4loc", tiled).exit_code == 1  # exists: needs --overwrite


def test_footprints_past_the_edge_keep_their_share_and_validate_agrees(tiled, tmp_path):
    """Mosaic x in 1000..2024 m. A nadir view at 150 m, hfov 60 and yaw 0 is W = 2 * 150 * tan(30 deg) = 173.2 m
    wide along x: a camera 0.2 W inside the east edge has 0.5 + 0.2 = 70% of its footprint on the mosaic."""
    from gtauav_build.quality.validate import validate

    w = 2 * 150 * math.tan(math.radians(30))
    rows = [good_row(i, yaw=0.0) for i in range(20)]
    rows[0]["x"] = 2024.0 - 0.2 * w
    rows[0]["y"] = 4600.0
    r = invoke("-q", "pair", tiled, "--poses", poses_file(tmp_path, rows))
    assert r.exit_code == 0, r.output
    q = {row["row"]: row for row in pq.read_table(tiled / "queries.parquet").to_pylist()}
    assert q[1]["in_map_share"] == pytest.approx(0.7, abs=1e-6) and q[2]["in_map_share"] == 1.0
    found = {f.check + ":" + f.level: f for f in validate(tiled, decode=False).findings}
    assert "geometry:error" not in found and found["geometry:info"].ids == [q[1]["query_id"]]
    # a stricter rule refuses it, with its share named
    r = invoke("-q", "pair", tiled, "--poses", poses_file(tmp_path, rows), "--min-in-map", "0.8", "--overwrite")
    assert r.exit_code == 0, r.output
    rej = pq.read_table(tiled / "rejects.parquet").to_pylist()
    assert [x["row"] for x in rej] == [1] and "only 70% of the footprint lies on the mosaic" in rej[0]["reason"]
    assert "geometry:error" not in {f.check + ":" + f.level for f in validate(tiled, decode=False).findings}
    # a camera 4 m beyond the edge looks half onto the map: the footprint rule decides, not the position
    rows[0]["x"] = 2024.0 + 4.0
    r = invoke("-q", "pair", tiled, "--poses", poses_file(tmp_path, rows), "--min-in-map", "0.4", "--overwrite")
    assert r.exit_code == 0, r.output
    q = {row["row"]: row for row in pq.read_table(tiled / "queries.parquet").to_pylist()}
    assert q[1]["in_map_share"] == pytest.approx(0.5 - 4.0 / w, abs=1e-6)
    # refused at the default 0.5, the summary naming the row, its image and its values
    from gtauav_build.pairing.build import PairOptions, build_pairs

    summary = build_pairs(tiled, poses_file(tmp_path, rows), PairOptions(), overwrite=True)
    text = "\n".join(summary.lines())
    assert f"row 1 ({rows[0]['image']}): camera position (2028.0, 4600.0) lies outside the mosaic" in text
    assert "only 48% of the footprint lies on the mosaic (--min-in-map 0.5)" in text


def test_two_images_with_one_query_id_are_told_apart_from_a_repeated_name(tiled, tmp_path):
    rows = [good_row(i) for i in range(20)]
    rows[3]["image"] = rows[0]["image"].replace(".png", ".jpg")  # same stem, another file
    r = invoke("-q", "pair", tiled, "--poses", poses_file(tmp_path, rows), "--overwrite")
    assert r.exit_code == 0, r.output
    rej = pq.read_table(tiled / "rejects.parquet").to_pylist()
    assert [x["row"] for x in rej] == [4]
    assert f"has the query id {rows[0]['image'][:-4]!r} of row 1's {rows[0]['image']!r}" in rej[0]["reason"]


def test_an_export_killed_between_its_two_renames_is_redone_not_refused(tiled, tmp_path, monkeypatch):
    """#24 item 8: train.json new and test.json old after a kill; the rerun writes both again by itself."""
    import os

    from gtauav_build.interop import game4loc

    assert invoke("-q", "pair", tiled, "--poses", sampled(tiled, tmp_path), "--split", "cross-area").exit_code == 0
    assert invoke("-q", "export", "game4loc", tiled).exit_code == 0
    test_file = tiled / "cross-area-drone2sate-test.json"
    test_file.write_text("[]\n")  # stands for the test file of an older export
    renames = []

    def killed_after_one(src, dst):
        if renames:
            raise KeyboardInterrupt  # the kill, after the first rename
        renames.append(dst)
        os.rename(src, dst)

    monkeypatch.setattr(game4loc.os, "replace", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        game4loc.export_game4loc(tiled, overwrite=True)
    monkeypatch.undo()
    assert test_file.read_text() == "[]\n"  # the pair is mixed now
    r = invoke("-q", "export", "game4loc", tiled)  # no --overwrite: the record says it was in progress
    assert r.exit_code == 0, r.output
    assert json.loads(test_file.read_text()) != []
    assert invoke("-q", "export", "game4loc", tiled).exit_code == 1  # committed: needs --overwrite again


def test_the_label_rule_at_its_edges():
    """One rule (tables/labels.py): IoU > pos positive, pos >= IoU > semi semi-positive, else no pair."""
    from gtauav_build.errors import UsageError
    from gtauav_build.tables.labels import Thresholds, label_set

    rule = Thresholds(0.39, 0.14)
    assert rule.label([0.39000001, 0.39, 0.14000001, 0.14, 0.0]).tolist() == [
        "positive", "semipositive", "semipositive", "none", "none"]
    from gtauav_build.tables.labels import LABELS

    assert [LABELS[c] for c in rule.codes([0.39000001, 0.39, 0.14000001, 0.14, 0.0])] == rule.label(
        [0.39000001, 0.39, 0.14000001, 0.14, 0.0]).tolist()
    assert label_set("positive+semipositive", "--positives") == {"positive", "semipositive"}
    with pytest.raises(UsageError, match="--train-pairs 'pos': choose positive or positive\\+semipositive"):
        label_set("pos", "--train-pairs")
    with pytest.raises(UsageError, match="--semi 0.5 and --pos 0.39"):
        Thresholds(0.39, 0.5).check()


def pairing_digests(ds, summary) -> list:
    """The three tables' bytes, dataset.json's pairing section, and the summary's lines but the timing."""
    import hashlib

    section = {k: v for k, v in json.loads((ds / "dataset.json").read_text())["pairing"].items()
               if k not in ("finished", "started", "seconds")}
    return ([hashlib.sha256((ds / f"{t}.parquet").read_bytes()).hexdigest() for t in ("queries", "pairs", "rejects")]
            + [section, summary.lines()[:-1]])


@pytest.mark.parametrize("split", ["same-area", "cross-area"])
def test_pairing_in_blocks_writes_the_same_bytes(tiled, tmp_path, monkeypatch, split):
    """Footprints are paired, and their polygons made, PAIR_BLOCK at a time, and a pose file is read, judged and
    paired POSE_BLOCK rows at a time past ONE_PASS rows (bounded memory for ten million poses): with blocks of 7
    footprints and of 16 pose rows, every table is the same file, byte for byte, as in one block, and the manifest and summary agree
    (refusals in several blocks, a query id repeated across blocks, the same-area draw over blocks)."""
    import shutil

    from gtauav_build.pairing import build

    rows = [good_row(i, yaw=(37.0 * i) % 360 - 180, alt=90.0 + (7 * i) % 120) for i in range(60)]
    rows[3]["alt"], rows[40]["pitch"], rows[21]["x"] = -1.0, 120.0, 99999.0
    rows[50]["image"] = rows[2]["image"].replace(".png", ".jpg")  # the query id of a row in another block
    poses = poses_file(tmp_path, rows)
    digests, calls = [], []
    pair_footprints = build.pair_footprints
    monkeypatch.setattr(build, "pair_footprints", lambda *a, **k: calls.append(len(a[0])) or pair_footprints(*a, **k))
    for block, one_pass in ((1 << 17, 1 << 20), (7, 1 << 20), (7, 30)):
        ds = tmp_path / f"ds{block}-{one_pass}"
        shutil.copytree(tiled, ds)
        monkeypatch.setattr(build, "PAIR_BLOCK", block)
        monkeypatch.setattr(build, "ONE_PASS", one_pass)
        monkeypatch.setattr(build, "POSE_BLOCK", min(one_pass, 16))
        calls.clear()
        s = build.build_pairs(ds, poses, build.PairOptions(split=split), overwrite=True)
        digests.append(pairing_digests(ds, s))
        assert sum(s.pairs_by_label_zoom.values()) > 60
        n = s.accepted
        if one_pass > len(rows):
            assert n > 7 and calls == ([n] if block > n else [7] * (n // 7) + [n % 7] * (n % 7 > 0))  # in blocks
        else:
            assert len(calls) >= 4 and max(calls) <= 7
    assert digests[0] == digests[1] == digests[2]
    rejects = {r["row"]: r["reason"] for r in pq.read_table(ds / "rejects.parquet").to_pylist()}
    assert {4, 22, 41, 51} <= set(rejects) and (split == "cross-area" or len(rejects) == 4)
    assert "has the query id 'img002' of row 3's 'img002.png'" in rejects[51]
    assert split == "same-area" or sum("straddles" in r for r in rejects.values()) > 20


def test_a_pose_file_that_changes_its_types_midway_is_read_whole(tmp_path, monkeypatch):
    """A CSV or JSON Lines file is streamed with the types of its first block; a later block that does not fit them
    (JSON integers turning fractional, a word in a number column) is read as the whole-file reader reads it, so the
    values and the errors are the same in blocks as at once."""
    import pyarrow as pa
    from pyarrow import json as pajson

    from gtauav_build.errors import InputError
    from gtauav_build.pairing import poses as poses_module
    from gtauav_build.pairing.poses import read_pose_blocks, read_pose_table

    monkeypatch.setattr(poses_module, "STREAM_BYTES", 512)
    rows = [good_row(i) for i in range(80)]
    rows[70]["width"] = 512.5
    jsonl = tmp_path / "p.jsonl"
    jsonl.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert pajson.open_json(jsonl, read_options=pajson.ReadOptions(block_size=512)).schema.field("width").type == pa.int64()
    blocks = list(read_pose_blocks(jsonl, 16))
    assert [b.num_rows for b in blocks] == [16] * 5
    width = np.concatenate([b.column("width").to_numpy().astype(float) for b in blocks])
    assert width[70] == 512.5 and width[69] == 512
    bad = tmp_path / "bad.csv"
    lines = [",".join(rows[0])] + [",".join(str(v) for v in r.values()) for r in rows]
    lines[76] = lines[76].replace(",750.0,", ",ten,")  # row 76's yaw
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as whole:
        poses_module.poses_from_table(read_pose_table(bad), bad)
    with pytest.raises(InputError) as streamed:
        for k, block in enumerate(read_pose_blocks(bad, 16)):
            poses_module.poses_from_table(block, bad, first_row=16 * k)
    assert str(streamed.value) == str(whole.value) and "row 76, column 'yaw': 'ten' is not a number" in str(whole.value)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.text(alphabet="ab./\\ \x00é", max_size=8), max_size=20))
def test_query_ids_are_pathlibs_stems(names):
    """poses.query_ids computes a plain name's stem directly (a million names a second); it is pathlib's stem for
    every name, folders, dots and empty ones included."""
    from pathlib import Path

    from gtauav_build.pairing.poses import query_ids

    assert query_ids(names) == [Path(n).stem for n in names]


def test_repeated_query_ids_are_found_by_text_not_by_hash(monkeypatch):
    """find_duplicates keeps 64-bit hashes of the query ids and compares the rows that share one by their text:
    with every hash forced equal, the duplicates (and each one's first row and image) are those of the plain
    dictionary walk check_rows did, given in blocks or at once."""
    from pathlib import Path

    from gtauav_build.pairing import poses as poses_module

    names = np.array(["a.png", "b.png", "", "a.jpg", "c.png", "b.png", "", "c", "x/a.png", "d.png"], dtype=object)
    first, expected = {}, []
    for i, name in enumerate(names):  # the walk check_rows did before the file came in blocks
        stem = Path(name).stem
        if name and stem in first:
            expected.append((i, first[stem], names[first[stem]]))
        else:
            first.setdefault(stem, i)
    blocks = [names[:4], names[4:7], names[7:]]
    found = [poses_module.find_duplicates(names), poses_module.find_duplicates(iter(blocks), lambda: blocks)]
    monkeypatch.setattr(poses_module, "hash", lambda text: 7, raising=False)  # every id collides
    found.append(poses_module.find_duplicates(iter(blocks), lambda: blocks))
    for d in found:
        assert list(zip(d.rows.tolist(), d.first.tolist(), d.first_image.tolist())) == expected
    assert [r for r, _, _ in expected] == [3, 5, 7, 8]
