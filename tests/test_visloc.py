"""`gtauav import visloc`: a small release in the real layout, checked against pyproj and hand-worked values."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from .conftest import invoke, smooth_rgb, write_geotiff

HEADER = "num,filename,date,lat,lon,height,Omega,Kappa,Phi1,Phi2"
DEG = 0.00002  # map pixel size in degrees (about 2 m)
SIZE = 640  # map side in pixels
# flight -> (west, north) of its map; 01 and 02 lie in UTM zone 50, 03 in zone 48
MAPS = {"01": (115.90, 29.80), "02": (115.95, 29.80), "03": (102.70, 25.00)}
HEIGHT, F35 = 300.0, 24  # flight height (m) and 35 mm-equivalent focal length of the photos


def _photo(path: Path, f35: int | None, w=160, h=120, seed=0):
    from PIL import Image

    im = Image.fromarray(smooth_rgb(h, w, seed))
    if f35 is None:
        im.save(path, "JPEG")
        return
    exif = Image.Exif()
    exif.get_ifd(0x8769)[41989] = f35
    im.save(path, "JPEG", exif=exif.tobytes())


def _flight_rows(name: str) -> list[tuple]:
    """Five photos along the middle of the map, heading Phi1 = 0, 90, 180, 270, 45."""
    west, north = MAPS[name]
    lat = north - SIZE * DEG * 0.375  # mid-row at zoom 2, so that some footprints meet a tile squarely
    rows = []
    for k, phi1 in enumerate((0.0, 90.0, 180.0, 270.0, 45.0)):
        lon = west + SIZE * DEG * (0.3 + 0.1 * k)
        rows.append((k + 1, f"{name}_{k + 1:04d}.JPG", "2022-05-01", lat, lon, HEIGHT, 0.5, -0.3, phi1, phi1 + 1))
    return rows


def make_release(root: Path, space_in_range_name=True) -> Path:
    root.mkdir()
    range_rows = ["mapname,LT_lat_map,LT_lon_map,RB_lat_map,RB_lon_map,region"]
    for i, (name, (west, north)) in enumerate(MAPS.items()):
        d = root / name
        (d / "drone").mkdir(parents=True)
        east, south = west + SIZE * DEG, north - SIZE * DEG
        tif = d / f"satellite{name}.tif"
        if name == "02":  # no georeferencing: the range file must place it
            from PIL import Image

            Image.fromarray(smooth_rgb(SIZE, SIZE, i)).save(tif)
        else:
            write_geotiff(tif, smooth_rgb(SIZE, SIZE, i), x0=west, y0=north, res=(DEG, DEG), crs="EPSG:4326")
        range_rows.append(f"satellite{name}.tif,{north},{west},{south},{east},region{name}")
        lines = [HEADER]
        for r in _flight_rows(name):
            lines.append(",".join(str(v) for v in r))
            _photo(d / "drone" / r[1], F35, seed=r[0])
        (d / f"{name}.csv").write_text("\n".join(lines) + "\n")
    fname = "satellite_ coordinates_range.csv" if space_in_range_name else "satellite_coordinates_range.csv"
    (root / fname).write_text("\n".join(range_rows) + "\n")
    return root


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    base = tmp_path_factory.mktemp("visloc")
    root = make_release(base / "UAV-VisLoc")
    ds = base / "ds"
    r = invoke("import", "visloc", root, ds, "--split", "cross-area", "--test-flights", "03")  # the old spelling
    assert r.exit_code == 0, r.output
    assert "--test-flights is deprecated; it is --test-maps" in r.output
    return root, ds


def _hfov_vfov(w=160, h=120, f35=F35):
    t = math.tan(math.atan(math.hypot(36, 24) / (2 * f35))) / math.hypot(w, h)
    return 2 * math.atan(t * w), 2 * math.atan(t * h)


def test_maps_tiled_in_their_own_utm_zones(imported):
    import json

    from pyproj import CRS

    _, ds = imported
    man = json.loads((ds / "dataset.json").read_text())
    maps = man["tiles"]["maps"]
    assert sorted(maps) == ["01", "02", "03"]
    assert CRS.from_wkt(maps["01"]["crs_wkt"]).to_epsg() == 32650
    assert CRS.from_wkt(maps["02"]["crs_wkt"]).to_epsg() == 32650
    assert CRS.from_wkt(maps["03"]["crs_wkt"]).to_epsg() == 32648
    tiles = pq.read_table(ds / "tiles.parquet").to_pydict()
    assert set(tiles["map"]) == {"01", "02", "03"}
    assert all(t.startswith(m + "/") for t, m in zip(tiles["tile_id"], tiles["map"]))
    assert all((ds / p).exists() for p in tiles["path"])
    # geometry is lon/lat; a tile is written only where it holds map pixels, so every tile meets its
    # map's range box, and the coarsest level covers the whole box
    import shapely

    geoms = shapely.from_wkb(tiles["geometry"])
    for name, (west, north) in MAPS.items():
        sel = [i for i, m in enumerate(tiles["map"]) if m == name]
        box = shapely.box(west, north - SIZE * DEG, west + SIZE * DEG, north)
        assert shapely.intersects(geoms[sel], box.buffer(-DEG)).all()
        z0 = [i for i in sel if tiles["zoom"][i] == min(tiles["zoom"][j] for j in sel)]
        assert shapely.union_all(geoms[z0]).buffer(DEG / 2).contains(box)


def test_positions_heading_and_camera_match_independent_values(imported):
    from pyproj import Transformer

    _, ds = imported
    rows = pq.read_table(ds / "queries.parquet").to_pylist()
    q = {r["query_id"]: r for r in rows}
    assert len(q) == 15
    hfov, vfov = _hfov_vfov()
    for name in MAPS:
        epsg = 32650 if name != "03" else 32648
        tr = Transformer.from_crs(4326, epsg, always_xy=True)
        for num, fname, _, lat, lon, h, _, _, phi1, _ in _flight_rows(name):
            row = q[Path(fname).stem]
            assert row["map"] == name
            x, y = tr.transform(lon, lat)
            assert row["cam_x"] == pytest.approx(x, abs=1e-6) and row["cam_y"] == pytest.approx(y, abs=1e-6)
            # nadir: the footprint centre is under the camera
            assert row["loc_x"] == pytest.approx(x, abs=1e-6) and row["loc_y"] == pytest.approx(y, abs=1e-6)
            assert row["yaw"] == phi1 and row["pitch"] == -90 and row["alt"] == h
            w, ln = 2 * h * math.tan(hfov / 2), 2 * h * math.tan(vfov / 2)
            assert row["footprint_area"] == pytest.approx(w * ln, rel=1e-7)  # UTM-sized coordinates
            # the top edge (tl -> tr) points to the right of the heading, and is w long
            top = np.array([row["corner_tr_x"] - row["corner_tl_x"], row["corner_tr_y"] - row["corner_tl_y"]])
            right = math.radians(phi1 + 90)
            assert top == pytest.approx([w * math.sin(right), w * math.cos(right)], abs=1e-6)


def test_cross_area_splits_by_flight_and_pairs_stay_on_their_map(imported):
    _, ds = imported
    q = pq.read_table(ds / "queries.parquet").to_pydict()
    assert {s for s, m in zip(q["split"], q["map"]) if m == "03"} == {"test"}
    assert {s for s, m in zip(q["split"], q["map"]) if m != "03"} == {"train"}
    p = pq.read_table(ds / "pairs.parquet").to_pydict()
    qmap = dict(zip(q["query_id"], q["map"]))
    assert len(p["tile_id"]) > 0
    assert all(t.split("/")[0] == qmap[k] for k, t in zip(p["query_id"], p["tile_id"]))
    assert "positive" in p["label"]
    # IoU recomputed with shapely from the tables' own metre columns (the query's and tile's map CRS)
    import shapely

    t = {r["tile_id"]: r for r in pq.read_table(ds / "tiles.parquet").to_pylist()}
    qr = {r["query_id"]: r for r in pq.read_table(ds / "queries.parquet").to_pylist()}
    for k, tid, iou in zip(p["query_id"], p["tile_id"], p["iou"]):
        r = qr[k]
        fp = shapely.Polygon([(r[f"corner_{c}_x"], r[f"corner_{c}_y"]) for c in ("tl", "tr", "br", "bl")])
        tb = shapely.box(t[tid]["minx"], t[tid]["miny"], t[tid]["maxx"], t[tid]["maxy"])
        assert iou == pytest.approx(fp.intersection(tb).area / fp.union(tb).area, abs=1e-7)


def test_eval_distances_across_maps_are_ground_distances(imported, tmp_path):
    """Each query's top-1 is forced to a chosen tile: Dis@1 must equal the geodesic distance (pyproj.Geod)."""
    import json

    from pyproj import CRS, Geod, Transformer

    _, ds = imported
    q = pq.read_table(ds / "queries.parquet").to_pydict()
    t = pq.read_table(ds / "tiles.parquet").to_pydict()
    man = json.loads((ds / "dataset.json").read_text())
    n_t = len(t["tile_id"])
    target = {}
    other = [i for i, m in enumerate(t["map"]) if m == "01"][0]  # most test queries (map 03) retrieve a map-01 tile
    own = [i for i, m in enumerate(t["map"]) if m == "03"][-1]  # and one retrieves a tile of its own map
    gal = np.eye(n_t, dtype=np.float32)
    qe = np.zeros((len(q["query_id"]), n_t), np.float32)
    for i, qid in enumerate(q["query_id"]):
        target[qid] = own if qid == "03_0002" else other
        qe[i, target[qid]] = 1.0
    np.save(tmp_path / "queries.npy", qe)
    np.save(tmp_path / "gallery.npy", gal)
    r = invoke("eval", ds, "--embeddings", tmp_path, "--out", tmp_path / "rep")
    assert r.exit_code == 0, r.output
    per = pq.read_table(tmp_path / "rep" / "per_query.parquet").to_pydict()
    geod = Geod(ellps="WGS84")

    def lonlat(x, y, name):
        tr = Transformer.from_crs(CRS.from_wkt(man["tiles"]["maps"][name]["crs_wkt"]), 4326, always_xy=True)
        return tr.transform(x, y)

    tx, ty = lonlat(t["center_x"][other], t["center_y"][other], "01")
    row = {k: i for i, k in enumerate(q["query_id"])}
    assert len(per["query_id"]) == 5  # the five test photos (flight 03)
    for qid, d in zip(per["query_id"], per["top1_distance_m"]):
        i = row[qid]
        if target[qid] == own:  # same map: planar, in the map's CRS, like pairs.distance
            want = math.hypot(q["loc_x"][i] - t["center_x"][own], q["loc_y"][i] - t["center_y"][own])
            assert d == pytest.approx(want, rel=1e-12)
            continue
        qx, qy = lonlat(q["loc_x"][i], q["loc_y"][i], q["map"][i])
        _, _, want = geod.inv(qx, qy, tx, ty)
        assert want > 1e6  # zones 48 and 50: over a thousand kilometres apart
        assert d == pytest.approx(want, rel=1e-9)


def test_train_runs_on_imported_dataset(imported, tmp_path):
    _, ds = imported
    r = invoke("train", ds, "--out", tmp_path / "run", "--epochs", "1", "--batch-size", "4", "--img-size", "32")
    assert r.exit_code == 0, r.output
    r = invoke("eval", ds, "--checkpoint", tmp_path / "run" / "last.pt", "--out", tmp_path / "rep")
    assert r.exit_code == 0, r.output
    import json

    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert m["settings"]["split"] == "test" and 0 <= m["metrics"]["recall@1"] <= 1
    tiles = pq.read_table(ds / "tiles.parquet").to_pydict()
    assert m["metrics"]["gallery"] == len(tiles["tile_id"])
    # --gallery test-area: the test flights' maps only
    r = invoke("eval", ds, "--checkpoint", tmp_path / "run" / "last.pt", "--out", tmp_path / "rep2",
               "--gallery", "test-area")
    assert r.exit_code == 0, r.output
    m2 = json.loads((tmp_path / "rep2" / "metrics.json").read_text())
    assert m2["metrics"]["gallery"] == sum(1 for x in tiles["map"] if x == "03")


def test_bad_rows_go_to_rejects_with_file_and_row(tmp_path):
    root = make_release(tmp_path / "rel", space_in_range_name=False)
    csv_path = root / "01" / "01.csv"
    lines = csv_path.read_text().splitlines()
    parts = lines[2].split(",")
    parts[3] = "abc"  # row 3: lat is no number
    lines[2] = ",".join(parts)
    (root / "01" / "drone" / "01_0004.JPG").unlink()  # row 5: photo missing
    csv_path.write_text("\n".join(lines) + "\n")
    r = invoke("import", "visloc", root, tmp_path / "ds", "--flights", "01,02")
    assert r.exit_code == 0, r.output
    rej = pq.read_table(tmp_path / "ds" / "rejects.parquet").to_pydict()
    by_row = {(row, src): reason for row, src, reason in zip(rej["row"], rej["source"], rej["reason"])}
    assert "lat 'abc' is not a number" in by_row[(3, str(csv_path))]
    assert "01_0004.JPG not found" in by_row[(5, str(csv_path))]
    q = pq.read_table(tmp_path / "ds" / "queries.parquet").to_pydict()
    assert len(q["query_id"]) == 8 and set(q["map"]) == {"01", "02"}


def test_unknown_header_and_missing_camera_are_clear(tmp_path):
    root = make_release(tmp_path / "rel")
    (root / "02" / "02.csv").write_text("id,name,latitude,longitude\n1,02_0001.JPG,29.8,115.9\n")
    r = invoke("import", "visloc", root, tmp_path / "ds")
    assert r.exit_code == 1
    assert "02.csv" in r.output and "row 1" in r.output and "filename" in r.output

    root2 = make_release(tmp_path / "rel2")
    for p in (root2 / "03" / "drone").iterdir():
        _photo(p, None)  # no EXIF focal length
    r = invoke("import", "visloc", root2, tmp_path / "ds2", "--flights", "03")
    assert r.exit_code == 1 and "--hfov" in r.output
    r = invoke("import", "visloc", root2, tmp_path / "ds2", "--flights", "03", "--hfov", "53.13")
    assert r.exit_code == 0, r.output
    q = pq.read_table(tmp_path / "ds2" / "queries.parquet").to_pydict()
    # --hfov 53.13 = 2 atan(1/2): the footprint is h wide and h * 120/160 deep
    assert q["footprint_area"][0] == pytest.approx(HEIGHT * HEIGHT * 0.75, rel=1e-4)


def test_range_file_corners_must_be_north_west_then_south_east(tmp_path):
    root = make_release(tmp_path / "rel")
    f = next(root.glob("satellite*range.csv"))
    lines = f.read_text().splitlines()
    p = lines[2].split(",")
    p[1], p[3] = p[3], p[1]  # swap north and south of map 02
    lines[2] = ",".join(p)
    f.write_text("\n".join(lines) + "\n")
    r = invoke("import", "visloc", root, tmp_path / "ds")
    assert r.exit_code == 1 and "row 3" in r.output and "satellite02.tif" in r.output


def test_validate_and_show_understand_several_maps(imported, tmp_path):
    import json

    _, ds = imported
    r = invoke("validate", ds, "--report", tmp_path / "v.json")
    rep = json.loads((tmp_path / "v.json").read_text())
    errors = [f for f in rep["findings"] if f["level"] == "error"]
    assert errors == [], errors
    r = invoke("show", "map", ds, "--out", tmp_path / "m.png")
    assert r.exit_code == 1 and "--map" in r.output and "01" in r.output
    r = invoke("show", "map", ds, "--out", tmp_path / "m.png", "--map", "03")
    assert r.exit_code == 0, r.output
    r = invoke("show", "query", ds, "03_0002", "--out", tmp_path / "q.png")
    assert r.exit_code == 0, r.output
    r = invoke("export", "game4loc", ds, "--out", tmp_path / "g4l")
    assert r.exit_code == 1 and "several maps" in r.output


def test_one_flight_exports_to_game4loc(tmp_path):
    import json

    root = make_release(tmp_path / "rel")
    ds = tmp_path / "ds"
    assert invoke("import", "visloc", root, ds, "--flights", "03").exit_code == 0
    r = invoke("export", "game4loc", ds, "--out", tmp_path / "g4l")
    assert r.exit_code == 0, r.output
    entries = json.loads((tmp_path / "g4l" / "same-area-drone2sate-train.json").read_text())
    entries += json.loads((tmp_path / "g4l" / "same-area-drone2sate-test.json").read_text())
    assert len(entries) == 5
    for e in entries:
        assert e["sate_img_dir"] == "maps/03/satellite"
        assert all((ds / e["sate_img_dir"] / n).exists() for n in e["pair_pos_semipos_sate_img_list"])


def test_warped_map_puts_a_landmark_where_pyproj_says(tmp_path):
    """A bright square at a known lon/lat lands on the warped (UTM) pixel that pyproj computes for it."""
    from pyproj import Transformer

    from gtauav_build.tiles.source import open_warped_mosaic

    rgb = np.full((SIZE, SIZE, 3), 30, np.uint8)
    r0, c0 = 100, 420  # landmark: rows 100..109, columns 420..429
    rgb[r0:r0 + 10, c0:c0 + 10] = 250
    west, north = 115.90, 29.80
    tif = write_geotiff(tmp_path / "m.tif", rgb, x0=west, y0=north, res=(DEG, DEG), crs="EPSG:4326")
    lon, lat = west + (c0 + 5) * DEG, north - (r0 + 5) * DEG  # the landmark's centre
    with open_warped_mosaic(tif) as m:
        x, y = Transformer.from_crs(4326, 32650, always_xy=True).transform(lon, lat)
        col, row = int((x - m.x0) / m.res_x), int((m.y0 - y) / m.res_y)
        px, valid = m.read(row - 1, row + 2, col - 1, col + 2)
        assert px.min() > 200 and valid.all()
        # the corners of the warped raster lie outside the (rotated) map: no data there
        _, corner = m.read(0, 2, 0, 2)
        assert corner.sum() == 0


def test_range_file_disagreeing_with_the_geotiff_is_reported_and_the_file_wins(tmp_path):
    root = make_release(tmp_path / "rel")
    f = next(root.glob("satellite*range.csv"))
    lines = f.read_text().splitlines()
    p = lines[1].split(",")  # map 01: shift the corners 10 pixels east
    p[2], p[4] = str(float(p[2]) + 10 * DEG), str(float(p[4]) + 10 * DEG)
    lines[1] = ",".join(p)
    f.write_text("\n".join(lines) + "\n")
    r = invoke("import", "visloc", root, tmp_path / "ds", "--flights", "01")
    assert r.exit_code == 0, r.output
    assert "differ by 10.0 pixels; using the file's" in r.output
    q = pq.read_table(tmp_path / "ds" / "queries.parquet").to_pylist()
    assert len(q) == 5  # the file's georeferencing: every photo still lies on its map


def test_rerun_resumes_and_other_arguments_need_overwrite(tmp_path):
    root = make_release(tmp_path / "rel")
    ds = tmp_path / "ds"
    assert invoke("import", "visloc", root, ds, "--flights", "01").exit_code == 0
    before = pq.read_table(ds / "pairs.parquet").to_pydict()
    stamp = {p: p.stat().st_mtime_ns for p in (ds / "maps" / "01" / "satellite").iterdir()}
    r = invoke("import", "visloc", root, ds, "--flights", "01")
    assert r.exit_code == 0 and "up to date" in r.output
    assert {p: p.stat().st_mtime_ns for p in (ds / "maps" / "01" / "satellite").iterdir()} == stamp
    assert pq.read_table(ds / "pairs.parquet").to_pydict() == before
    r = invoke("import", "visloc", root, ds, "--flights", "01", "--yaw-column", "Phi2")
    assert r.exit_code == 1 and "--overwrite" in r.output
    r = invoke("import", "visloc", root, ds, "--flights", "01", "--yaw-column", "Phi2", "--overwrite")
    assert r.exit_code == 0, r.output
    yaw = {q["query_id"]: q["yaw"] for q in pq.read_table(ds / "queries.parquet").to_pylist()}
    assert yaw["01_0002"] == 91.0  # Phi2 = Phi1 + 1 in the fixture


def test_tile_refuses_degrees_unless_asked_to_warp(tmp_path):
    import json

    from pyproj import CRS

    tif = write_geotiff(tmp_path / "m.tif", smooth_rgb(300, 400), x0=102.7, y0=25.0, res=(DEG, DEG), crs="EPSG:4326")
    r = invoke("tile", tif, tmp_path / "a", "--zooms", "1-2")
    assert r.exit_code == 1 and "--warp" in r.output and "EPSG:32648" in r.output
    r = invoke("tile", tif, tmp_path / "b", "--zooms", "1-2", "--warp", "--crs", "EPSG:4326")
    assert r.exit_code == 2 and "projected" in r.output
    r = invoke("tile", tif, tmp_path / "c", "--zooms", "1-2", "--warp")
    assert r.exit_code == 0, r.output
    man = json.loads((tmp_path / "c" / "dataset.json").read_text())
    assert CRS.from_wkt(man["tiles"]["crs_wkt"]).to_epsg() == 32648
    r = invoke("pair", tmp_path / "c", "--poses", tmp_path / "none.csv", "--split", "cross-area", "--test-maps", "01")
    assert r.exit_code == 2 and "multi-map dataset" in r.output


def test_pairing_a_multi_map_dataset_needs_each_rows_map(imported, tmp_path):
    import csv

    _, ds = imported
    rows = list(csv.DictReader(open(ds / "visloc_poses.csv")))
    no_map = tmp_path / "no_map.csv"
    with open(no_map, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k in rows[0] if k != "map"])
        w.writeheader()
        w.writerows({k: v for k, v in r.items() if k != "map"} for r in rows)
    work = tmp_path / "ds"
    import shutil

    shutil.copytree(ds, work, symlinks=True)
    r = invoke("pair", work, "--poses", no_map, "--overwrite")
    assert r.exit_code == 1 and "`map` column" in r.output and "01, 02, 03" in r.output
    rows[0]["map"] = "99"
    bad = tmp_path / "bad_map.csv"
    with open(bad, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    r = invoke("pair", work, "--poses", bad, "--overwrite", "--split", "cross-area", "--test-maps", "02")
    assert r.exit_code == 0, r.output
    rej = pq.read_table(work / "rejects.parquet").to_pydict()
    assert rej["row"] == [1] and "map '99' is not one of the dataset's maps" in rej["reason"][0]
    q = pq.read_table(work / "queries.parquet").to_pydict()
    assert {m for m, s in zip(q["map"], q["split"]) if s == "test"} == {"02"}
    r = invoke("pair", work, "--poses", bad, "--overwrite", "--split", "cross-area", "--test-maps", "01,02,03")
    assert r.exit_code == 2 and "every map" in r.output
    r = invoke("pair", work, "--poses", bad, "--overwrite", "--split", "cross-area", "--test-maps", "7")
    assert r.exit_code == 2 and "not maps of" in r.output


def test_localize_on_several_maps_reports_each_estimate_in_its_map(imported, tmp_path):
    """Photos of random content never match: every query falls back to its top-1 tile, in that tile's map,
    and the error to a tile of another map is the geodesic distance."""
    import json

    from pyproj import CRS, Geod, Transformer

    _, ds = imported
    q = pq.read_table(ds / "queries.parquet").to_pydict()
    t = pq.read_table(ds / "tiles.parquet").to_pydict()
    man = json.loads((ds / "dataset.json").read_text())
    other = [i for i, m in enumerate(t["map"]) if m == "01"][0]
    gal = np.eye(len(t["tile_id"]), dtype=np.float32)
    qe = np.zeros((len(q["query_id"]), len(t["tile_id"])), np.float32)
    qe[:, other] = 1.0
    np.save(tmp_path / "queries.npy", qe)
    np.save(tmp_path / "gallery.npy", gal)
    for where in ("footprint", "camera"):
        out = tmp_path / where
        r = invoke("-q", "localize", ds, "--embeddings", tmp_path, "--out", out, "--top-k", "1",
                   "--query-location", where, "--workers", "1")
        assert r.exit_code == 0, r.output
        rows = pq.read_table(out / "localized.parquet").to_pylist()
        assert len(rows) == 5 and all(r["fallback"] and r["reason"] for r in rows)
        tr = Transformer.from_crs(CRS.from_wkt(man["tiles"]["maps"]["01"]["crs_wkt"]), 4326, always_xy=True)
        lon, lat = tr.transform(t["center_x"][other], t["center_y"][other])
        geod = Geod(ellps="WGS84")
        for row in rows:
            assert row["map"] == "01" and row["tile_id"] == t["tile_id"][other]
            assert row["lon"] == pytest.approx(lon) and row["lat"] == pytest.approx(lat)
            i = q["query_id"].index(row["query_id"])
            qtr = Transformer.from_crs(CRS.from_wkt(man["tiles"]["maps"][q["map"][i]]["crs_wkt"]), 4326, always_xy=True)
            qlon, qlat = qtr.transform(row["true_x"], row["true_y"])
            assert row["error_m"] == pytest.approx(geod.inv(qlon, qlat, lon, lat)[2], rel=1e-9)
            assert row["error_m"] == pytest.approx(row["retrieval_error_m"], rel=1e-9)


def test_heights_above_sea_level_on_a_dem_pair_as_heights_above_its_ground(tmp_path):
    """UAV-VisLoc's heights are above sea level: over a DEM at 120 m everywhere, `--dem` must pair as
    `--ground-elevation 120` does on flat ground."""
    import rasterio
    from rasterio.transform import from_origin

    root = make_release(tmp_path / "UAV-VisLoc")
    dem = tmp_path / "dem.tif"
    with rasterio.open(dem, "w", driver="GTiff", width=1500, height=600, count=1, dtype="float32", crs="EPSG:4326",
                       transform=from_origin(102.5, 30.0, 0.01, 0.01)) as dst:
        dst.write(np.full((600, 1500), 120.0, np.float32), 1)
    flat, on = tmp_path / "flat", tmp_path / "on"
    assert invoke("-q", "import", "visloc", root, flat, "--ground-elevation", "120").exit_code == 0
    r = invoke("-q", "import", "visloc", root, on, "--dem", dem)
    assert r.exit_code == 0, r.output

    def pairs(ds):
        t = pq.read_table(ds / "pairs.parquet").to_pydict()
        return {(q, k): v for q, k, v in zip(t["query_id"], t["tile_id"], t["iou"])}

    a, b = pairs(flat), pairs(on)
    assert a and a.keys() == b.keys() and max(abs(a[k] - b[k]) for k in a) < 1e-6
    q = pq.read_table(on / "queries.parquet", columns=["alt_ref", "ground_z"]).to_pydict()
    assert set(q["alt_ref"]) == {"asl"} and np.allclose(q["ground_z"], 120.0)
    r = invoke("validate", on, "--no-decode")  # outlines back in each map's metres: IoUs check out
    assert r.exit_code == 0 and "0 error(s)" in r.stdout, r.stdout
    r = invoke("-q", "import", "visloc", root, tmp_path / "both", "--dem", dem, "--ground-elevation", "5")
    assert r.exit_code == 2 and "not both" in r.output
