"""A flight as it comes from a DJI camera, end to end: full-size photos with GPS in EXIF and gimbal
angles in XMP, one of them with a yaw flipped by 180 degrees, a photo far off the map and a corrupt one.

The photos are views rendered at 4000 x 2250 (a Phantom 3's 16:9 frame, 20 mm equivalent) from the
same synthetic world the tiles are cut from, 5 cm per pixel on the ground, against tiles 8-16x
coarser: SIFT on the photo as it is meets tiles at another scale. Truth is the pose each view was
rendered from, independent of the matching; the flipped photo is rendered facing south while its
metadata says north.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from pyarrow import csv
from pyproj import Transformer

from gtauav_build.synth.mosaic import write_mosaic
from gtauav_build.synth.render import Texture, render_view
from gtauav_build.synth.style import apply_style
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke
from .test_photos import write_photo

W, H = 4000, 2250
FX = 20 * math.hypot(4000, 3000) / math.hypot(36, 24)  # 35 mm equivalent 20 on the full width of a 4:3 sensor
GSD = 0.05  # metres per photo pixel at nadir
ALT = GSD * FX
CENTRE = (500000.0 + 102.4, 4500000.0 - 102.4)  # the middle of the 204.8 m world
TO_LONLAT = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True)


def _dji_photo(path, pixels, x, y, yaw_in_metadata):
    lon, lat = TO_LONLAT.transform(x, y)
    xmp = {"RelativeAltitude": f"+{ALT:.2f}", "GimbalRollDegree": "+0.00", "GimbalPitchDegree": "-90.00",
           "GimbalYawDegree": f"{yaw_in_metadata:+.2f}", "FlightYawDegree": f"{yaw_in_metadata:+.2f}"}
    return write_photo(path, (W, H), gps=(lat, lon, ALT + 12.0), camera={41989: 20}, xmp=xmp, pixels=pixels)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("flight")
    world = write_mosaic(tmp / "world.tif", size=2048, gsd=0.1, seed=11)
    with open_mosaic(world) as m:
        tex = Texture.from_mosaic(m)
    photos = tmp / "photos"
    photos.mkdir()
    for name, true_yaw, meta_yaw in (("DJI_0001.JPG", 0.0, 0.0), ("DJI_0002.JPG", 180.0, 0.0)):
        pose = dict(x=CENTRE[0], y=CENTRE[1], alt=ALT, roll=0.0, pitch=-90.0, yaw=true_yaw, fx=FX, fy=FX, cx=W / 2,
                    cy=H / 2)
        _dji_photo(photos / name, apply_style(render_view(tex, pose, W, H), "mild", 1), *CENTRE, meta_yaw)
    far = np.full((H, W, 3), 90, np.uint8)
    _dji_photo(photos / "DJI_0003.JPG", far, CENTRE[0] + 3000.0, CENTRE[1], 0.0)  # 3 km east of the map
    good = (photos / "DJI_0001.JPG").read_bytes()
    (photos / "DJI_0004.JPG").write_bytes(good[: len(good) // 3])  # a copy that stopped a third of the way
    ds = tmp / "ds"
    r = invoke("poses", "from-images", photos, "--out", tmp / "poses.csv", "--dataset", ds)
    assert r.exit_code == 0, r.output
    rejects = {x["image"]: x["reason"] for x in csv.read_csv(tmp / "poses.rejects.csv").to_pylist()}
    assert list(rejects) == ["DJI_0004.JPG"] and "truncated" in rejects["DJI_0004.JPG"]
    r = invoke("-q", "tile", world, ds, "--zooms", "auto", "--poses", tmp / "poses.csv")
    assert r.exit_code == 0, r.output
    r = invoke("-q", "pair", ds, "--poses", tmp / "poses.csv", "--test-fraction", "1")
    assert r.exit_code == 0, r.output
    rej = pq.read_table(ds / "rejects.parquet").to_pylist()
    assert [x["image"] for x in rej] == ["DJI_0003.JPG"] and "lies outside the mosaic" in rej[0]["reason"]
    return {"tmp": tmp, "ds": ds, "world": world}


def _oracle_embeddings(ds, folder):
    """One-hot gallery; each query's vector is its best positive tile's (retrieval is not under test)."""
    tiles = pq.read_table(ds / "tiles.parquet").column("tile_id").to_pylist()
    queries = pq.read_table(ds / "queries.parquet").column("query_id").to_pylist()
    best = {}
    for p in pq.read_table(ds / "pairs.parquet").to_pylist():
        if p["iou"] > best.get(p["query_id"], (0.0, None))[0]:
            best[p["query_id"]] = (p["iou"], p["tile_id"])
    ge = np.eye(len(tiles), dtype=np.float32)
    folder.mkdir(exist_ok=True)
    np.save(folder / "gallery.npy", ge)
    np.save(folder / "queries.npy", np.stack([ge[tiles.index(best[q][1])] for q in queries]))
    return folder


def test_full_size_photos_localize_and_the_flipped_heading_is_named(flight):
    ds, tmp = flight["ds"], flight["tmp"]
    emb = _oracle_embeddings(ds, tmp / "emb")
    loc = tmp / "loc"
    r = invoke("-q", "localize", ds, "--embeddings", emb, "--out", loc, "--queries-from", "all", "--top-k", "2",
               "--query-location", "camera", "--workers", "1")
    assert r.exit_code == 0, r.output
    rows = {x["query_id"]: x for x in pq.read_table(loc / "localized.parquet").to_pylist()}
    assert sorted(rows) == ["DJI_0001", "DJI_0002"]
    for q, true_heading in (("DJI_0001", 0.0), ("DJI_0002", 180.0)):
        row = rows[q]
        assert row["localized"], row["reason"]
        assert math.hypot(row["x"] - CENTRE[0], row["y"] - CENTRE[1]) < 3.0, row
        assert math.hypot(row["camera_x"] - CENTRE[0], row["camera_y"] - CENTRE[1]) < 3.0, row
        assert row["camera_height_m"] == pytest.approx(ALT, rel=0.05)
        gap = abs((row["heading_deg"] - true_heading + 180) % 360 - 180)
        assert gap < 3.0 and abs(row["pitch_deg"] + 90) < 3.0 and abs(row["roll_deg"]) < 3.0, row
    assert rows["DJI_0001"]["heading_disagrees"] is False and rows["DJI_0002"]["heading_disagrees"] is True
    metrics = json.loads((loc / "metrics.json").read_text())
    assert metrics["heading"]["disagreeing_queries"] == ["DJI_0002"]
    # the disagreeing photo is named by validate and by show query
    r = invoke("validate", ds, "--localized", loc, "--no-decode")
    assert "heading" in r.output and "DJI_0002 180 deg" in r.output
    r = invoke("show", "query", ds, "DJI_0002", "--out", tmp / "q.png", "--localized", loc)
    assert r.exit_code == 0, r.output
    assert cv2.imread(str(tmp / "q.png")) is not None
    # refined poses carry the matched heading; pairing them again keeps every photo
    r = invoke("-q", "poses", "refine", ds, "--localized", loc, "--out", tmp / "refined.csv")
    assert r.exit_code == 0, r.output
    refined = {x["image"]: x for x in csv.read_csv(tmp / "refined.csv").to_pylist()}
    assert abs((refined["DJI_0002.JPG"]["yaw"] - 180 + 180) % 360 - 180) < 3.0
    assert refined["DJI_0002.JPG"]["yaw_source"] == "match"
    assert math.hypot(refined["DJI_0001.JPG"]["x"] - CENTRE[0], refined["DJI_0001.JPG"]["y"] - CENTRE[1]) < 3.0


def test_scoring_ones_own_flight_needs_no_workaround(flight, tmp_path):
    ds = flight["ds"]
    emb = _oracle_embeddings(ds, tmp_path / "emb")
    r = invoke("-q", "eval", ds, "--embeddings", emb, "--out", tmp_path / "all", "--queries-from", "all")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "all" / "metrics.json").read_text())["metrics"]["queries"] == 2
    # --test-fraction 1 put every photo in the test split: the train split is empty, and the error says what to do
    r = invoke("-q", "eval", ds, "--embeddings", emb, "--out", tmp_path / "train", "--queries-from", "train")
    assert r.exit_code == 1 and "--queries-from all" in r.output
    # a report may not land in the dataset's own folders
    for out in (ds, ds / "drone"):
        r = invoke("-q", "eval", ds, "--embeddings", emb, "--out", out, "--queries-from", "all")
        assert r.exit_code == 2 and "give a report folder of its own" in r.output
    assert not (ds / "metrics.json").exists()
    # a missing photo is named, with how to put it there, before any model is built
    image = ds / "drone" / "images" / "DJI_0001.JPG"
    kept = image.read_bytes()
    image.unlink()
    try:
        r = invoke("-q", "eval", ds, "--backbone", "no_such_backbone_is_built", "--out", tmp_path / "m", "--queries-from", "all")
        assert r.exit_code == 1 and "DJI_0001.JPG" in r.output and "poses from-images" in r.output, r.output
    finally:
        image.write_bytes(kept)
