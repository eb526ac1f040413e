"""`gtauav index` and `gtauav locate`: photos with no GPS found on the map they were taken over.

Photos are views rendered at known poses from the world the tiles are cut from, written as a
DJI camera writes them but without any GPS (XMP gimbal angles and relative altitude, EXIF 35 mm
focal length); truth is the pose each was rendered from. Bad input rides along: a photo of
another world, one with no metadata at all, and a truncated JPEG.
"""

from __future__ import annotations

import json
import math
import shutil

import pyarrow.parquet as pq
import pytest
from pyarrow import csv

from gtauav_build.synth.mosaic import write_mosaic
from gtauav_build.synth.render import Texture, render_view
from gtauav_build.synth.style import apply_style
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke
from .test_photos import write_photo

W, H, F35 = 1200, 675, 25
FX = F35 * math.hypot(1200, 900) / math.hypot(36, 24)  # a 16:9 crop of a 4:3 sensor's full width
ALT = 0.1 * FX  # 10 cm a pixel on the ground, tiles 2.5-5x coarser
ORIGIN = (500000.0, 4500000.0)
POSES = [("P1.JPG", 90.0, 80.0, 0.0), ("P2.JPG", 160.0, 170.0, 123.0), ("P3.JPG", 130.0, 120.0, 250.0)]
MODEL = ("--backbone", "tf_efficientnet_lite0", "--pretrained", "--img-size", "64")


def _render(tex, x, y, yaw):
    pose = dict(x=x, y=y, alt=ALT, roll=0.0, pitch=-90.0, yaw=yaw, fx=FX, fy=FX, cx=W / 2, cy=H / 2)
    return apply_style(render_view(tex, pose, W, H), "mild", 3)


def _xmp(yaw):
    return {"RelativeAltitude": f"+{ALT:.2f}", "GimbalPitchDegree": "-90.00", "GimbalYawDegree": f"{yaw:+.2f}",
            "GimbalRollDegree": "+0.00"}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("locate")
    world = write_mosaic(tmp / "world.tif", size=1024, gsd=0.25, seed=21)
    other = write_mosaic(tmp / "other.tif", size=1024, gsd=0.25, seed=99)
    ds = tmp / "ds"
    assert invoke("-q", "tile", world, ds, "--zooms", "1-2", "--offset", "0", "--offset", "128").exit_code == 0
    photos = tmp / "photos"
    photos.mkdir()
    with open_mosaic(world) as m:
        tex = Texture.from_mosaic(m)
    for name, east, south, yaw in POSES:  # no GPS anywhere in these files
        write_photo(photos / name, (W, H), camera={41989: F35}, xmp=_xmp(yaw),
                    pixels=_render(tex, ORIGIN[0] + east, ORIGIN[1] - south, yaw))
    with open_mosaic(other) as m:
        write_photo(photos / "ELSEWHERE.JPG", (W, H), camera={41989: F35}, xmp=_xmp(0.0),
                    pixels=_render(Texture.from_mosaic(m), ORIGIN[0] + 128, ORIGIN[1] - 128, 0.0))
    from PIL import Image  # the same view as P2, saved with no metadata at all: scales tried blind

    Image.fromarray(_render(tex, ORIGIN[0] + 160, ORIGIN[1] - 170, 123.0)).save(photos / "BARE.JPG", quality=90)
    good = (photos / "P1.JPG").read_bytes()
    (photos / "CUT.JPG").write_bytes(good[: len(good) // 3])
    index = tmp / "index"
    r = invoke("-q", "index", ds, *MODEL, "--out", index)
    assert r.exit_code == 0, r.output
    return {"tmp": tmp, "ds": ds, "photos": photos, "index": index, "world": world}


def _errors(fixes_dir):
    rows = {r["image"].rsplit("/", 1)[-1]: r for r in csv.read_csv(fixes_dir / "fixes.csv").to_pylist()}
    out = {}
    for name, east, south, yaw in POSES:
        r = rows[name]
        assert r["localized"], r["reason"]
        out[name] = (math.hypot(r["x"] - ORIGIN[0] - east, r["y"] - ORIGIN[1] + south),
                     abs((r["heading_deg"] - yaw + 180) % 360 - 180))
    return rows, out


def test_photos_without_gps_are_located_and_bad_ones_named(built):
    out = built["tmp"] / "fixes"
    r = invoke("-q", "locate", built["index"], built["photos"], "--out", out, "--top-k", "100")
    assert r.exit_code == 0, r.output
    rows, err = _errors(out)
    for name, (metres, degrees) in err.items():
        assert metres < 5.0 and degrees < 5.0, (name, metres, degrees)
    assert not rows["ELSEWHERE.JPG"]["localized"] and "no top-K tile matched" in rows["ELSEWHERE.JPG"]["reason"]
    assert not rows["CUT.JPG"]["localized"] and "not a readable image" in rows["CUT.JPG"]["reason"]
    # GeoParquet points in lon/lat (EPSG:32633 near 500 km E, 4500 km N: about 15 E, 40.6 N), null where not located
    t = pq.read_table(out / "fixes.parquet")
    geo = json.loads(t.schema.metadata[b"geo"])
    assert geo["primary_column"] == "position" and geo["columns"]["position"]["geometry_types"] == ["Point"]
    by_name = {p["image"].rsplit("/", 1)[-1]: p for p in t.to_pylist()}
    assert by_name["CUT.JPG"]["position"] is None and by_name["P1.JPG"]["position"] is not None
    assert 14.9 < by_name["P1.JPG"]["lon"] < 15.1 and 40.5 < by_name["P1.JPG"]["lat"] < 40.7
    bare = rows["BARE.JPG"]  # no focal length, height or attitude: a small scale pyramid, the view's centre
    assert bare["localized"] and math.hypot(bare["x"] - ORIGIN[0] - 160, bare["y"] - ORIGIN[1] + 170) < 5.0
    assert abs((bare["heading_deg"] - 123 + 180) % 360 - 180) < 5.0 and bare["height_m"] is None
    s = json.loads((out / "summary.json").read_text())
    assert s["photos"] == 6 and s["located"] == 4
    # one picture of a fix
    r = invoke("-q", "show", "locate", out, "P2.JPG", "--out", built["tmp"] / "fix.png")
    assert r.exit_code == 0 and (built["tmp"] / "fix.png").read_bytes()[:4] == b"\x89PNG"


def test_sequence_and_near_find_the_same_fixes(built):
    good = [built["photos"] / n for n, *_ in POSES]
    out = built["tmp"] / "seq"
    r = invoke("-q", "locate", built["index"], *good, "--out", out, "--top-k", "100", "--sequence")
    assert r.exit_code == 0, r.output
    rows, err = _errors(out)
    assert all(m < 5.0 for m, _ in err.values())
    assert [rows[n]["search"] for n, *_ in POSES][1:] == ["near the previous fix"] * 2
    lat, lon = rows["P1.JPG"]["lat"], rows["P1.JPG"]["lon"]
    r = invoke("-q", "locate", built["index"], good[0], "--out", built["tmp"] / "near", "--near", f"{lat},{lon}",
               "--radius", "150")
    assert r.exit_code == 0, r.output
    r = invoke("-q", "locate", built["index"], good[0], "--out", built["tmp"] / "far", "--near", "10,10",
               "--radius", "100")
    assert r.exit_code == 2 and "no tile of the index lies there" in r.output


def test_a_stale_index_or_another_model_is_refused_in_one_line(built, tmp_path):
    photo = built["photos"] / "P1.JPG"
    r = invoke("-q", "locate", built["index"], photo, "--out", tmp_path / "m", "--backbone", "tf_efficientnet_lite0",
               "--pretrained", "--img-size", "96")
    assert r.exit_code == 2 and "img_size 96 (the index was built with 64)" in r.output
    r = invoke("-q", "locate", built["index"], built["photos"] / "CUT.JPG", "--out", tmp_path / "none")
    assert r.exit_code == 1 and "no photo located" in r.output
    # the dataset re-tiled after the index was built: the index is stale
    ds = tmp_path / "ds"
    shutil.copytree(built["ds"], ds)
    idx = tmp_path / "index"
    shutil.copytree(built["index"], idx)
    record = json.loads((idx / "index.json").read_text())
    (idx / "index.json").write_text(json.dumps({**record, "dataset": str(ds)}))
    assert invoke("-q", "tile", built["world"], ds, "--zooms", "1-2", "--overwrite").exit_code == 0
    r = invoke("-q", "locate", idx, photo, "--out", tmp_path / "s")
    assert r.exit_code == 1 and "stale" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "s" / "summary.json").exists()


def test_exact_search_against_a_full_sort():
    """exact_top_k in chunks, the faiss flat index for batches, and a subset search, against argsort."""
    import numpy as np

    from gtauav_build.locate.index import FLAT_FROM, GalleryIndex, exact_top_k

    rng = np.random.default_rng(0)
    g = rng.standard_normal((5000, 32)).astype(np.float32)
    q = rng.standard_normal((FLAT_FROM + 4, 32)).astype(np.float32)
    ref = np.argsort(-(q @ g.T), axis=1, kind="stable")[:, :20]
    _, rows = exact_top_k(q, g, None, 20, chunk=700)  # merging across chunks
    np.testing.assert_array_equal(rows, ref)
    index = GalleryIndex(None, {"search": "exact"}, None, g)
    np.testing.assert_array_equal(index.search(q, 20)[1], ref)  # a batch: faiss's flat index
    np.testing.assert_array_equal(index.search(q[:2], 20)[1], ref[:2])  # one or two photos: numpy
    subset = np.arange(0, 5000, 7)
    sub_ref = subset[np.argsort(-(q @ g[subset].T), axis=1, kind="stable")[:, :5]]
    np.testing.assert_array_equal(index.search(q, 5, subset)[1], sub_ref)


def _one_line_refusal(r, code, needle):
    assert r.exit_code == code and needle in r.output, r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1, r.output


def test_an_index_or_fixes_go_only_where_nothing_else_lives(built, tmp_path):
    """#37 items 1 and 6: `index --out` into a dataset replaced its tiles.parquet; `locate --out` into the
    dataset or the index wrote fixes there."""
    other = tmp_path / "D2x"
    shutil.copytree(built["ds"], other)
    before = (other / "tiles.parquet").read_bytes()
    for out in (other, built["ds"], built["ds"] / "satellite"):
        r = invoke("-q", "index", built["ds"], *MODEL, "--out", out, "--overwrite")
        assert r.exit_code == 2 and "--out" in r.output and "Traceback" not in r.output, r.output
    assert (other / "tiles.parquet").read_bytes() == before and not (other / "index.json").exists()
    photo = built["photos"] / "P1.JPG"
    for out in (built["ds"], built["ds"] / "drone", built["index"], built["index"] / "fixes", other):
        r = invoke("-q", "locate", built["index"], photo, "--out", out)
        assert r.exit_code == 2 and "--out" in r.output, r.output
        assert not (out / "summary.json").exists() and not (out / "fixes.csv").exists()


PROBE = """import sys
from gtauav_build.tables.lock import writer_lock
try:
    with writer_lock(sys.argv[1]):
        print("took it")
except Exception as exc:
    print("refused:", exc)
"""


def test_locate_holds_its_dataset_while_it_matches(built, tmp_path, monkeypatch):
    """#37 item 2: a writer (`tile --overwrite`) of the index's dataset is refused while locate runs."""
    import subprocess
    import sys

    from gtauav_build.locate import run

    seen = []
    real = run._match

    def probing(*args, **kwargs):
        if not seen:
            seen.append(subprocess.run([sys.executable, "-c", PROBE, str(built["ds"])], capture_output=True,
                                       text=True).stdout)
        return real(*args, **kwargs)

    monkeypatch.setattr(run, "_match", probing)
    r = invoke("-q", "locate", built["index"], built["photos"] / "P1.JPG", "--out", tmp_path / "fx")
    assert r.exit_code == 0, r.output
    assert seen and seen[0].startswith("refused:") and "being read by" in seen[0], seen
    after = subprocess.run([sys.executable, "-c", PROBE, str(built["ds"])], capture_output=True, text=True).stdout
    assert after.startswith("took it")  # and released at the end


def test_forged_or_damaged_index_files_are_one_line_each(built, tmp_path):
    """#37 items 3, 4, 5 and 14: sizes, names and values read from an index are checked before use."""
    import numpy as np
    import pyarrow as pa

    photo = built["photos"] / "P1.JPG"
    emb = np.load(built["index"] / "embeddings.npy")
    record = json.loads((built["index"] / "index.json").read_text())

    def forged(name, edit_record=None, files=None):
        idx = tmp_path / name
        shutil.copytree(built["index"], idx)
        if edit_record is not None:
            (idx / "index.json").write_text(json.dumps(edit_record(json.loads(json.dumps(record)))))
        for fname, write in (files or {}).items():
            write(idx / fname)
        return invoke("-q", "locate", idx, photo, "--out", tmp_path / f"fx-{name}")

    def model(**kw):
        return lambda rec: {**rec, "model": {**rec["model"], **kw}}

    _one_line_refusal(forged("huge", model(img_size=30000)), 1, "model.img_size is 30000, but must be at most 2048")
    r = forged("net", model(backbone="no_such_net"))
    _one_line_refusal(r, 1, "index.json: its model (backbone 'no_such_net'")
    assert "--backbone no_such_net" not in r.output
    nan, inf = emb.copy(), emb.copy()
    nan[:] = np.nan
    inf[3, 5] = np.inf
    _one_line_refusal(forged("nan", files={"embeddings.npy": lambda p: np.save(p, nan)}), 1,
                      "embeddings.npy: row 1 (tile 1 of tiles.parquet) holds NaN or infinite values")
    _one_line_refusal(forged("inf", files={"embeddings.npy": lambda p: np.save(p, inf)}), 1,
                      "embeddings.npy: row 4 (tile 4 of tiles.parquet) holds NaN or infinite values")
    good = (built["index"] / "embeddings.npy").read_bytes()
    _one_line_refusal(forged("cut", files={"embeddings.npy": lambda p: p.write_bytes(good[: len(good) // 2])}), 1,
                      "embeddings.npy: not a readable embedding array")

    def declared(p):  # a real .npy header declaring 4e10 rows, then a few bytes
        with open(p, "wb") as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False,
                                                      "shape": (40_000_000_000, emb.shape[1])})
            fh.write(b"\0" * 64)

    _one_line_refusal(forged("rows", files={"embeddings.npy": declared}), 1, "embeddings.npy: not a readable")
    _one_line_refusal(forged("object", files={"embeddings.npy": lambda p: np.save(
        p, np.array([{"a": 1}] * len(emb), dtype=object), allow_pickle=True)}), 1, "embeddings.npy: not a readable")
    hnsw = {**record, "search": "hnsw", "hnsw": {"M": 32, "efConstruction": 80, "efSearch": 128}}
    _one_line_refusal(forged("noise", lambda rec: hnsw, {"hnsw.faiss": lambda p: p.write_bytes(
        np.random.default_rng(0).bytes(5000))}), 1, "hnsw.faiss: not a readable faiss index")
    import faiss

    from gtauav_build.locate.index import build_hnsw

    faiss.write_index(build_hnsw(emb), str(tmp_path / "real.faiss"))
    whole = (tmp_path / "real.faiss").read_bytes()
    _one_line_refusal(forged("short", lambda rec: hnsw, {"hnsw.faiss": lambda p: p.write_bytes(whole[:len(whole) // 2])}),
                      1, "hnsw.faiss: not a readable faiss index")
    assert forged("hnsw", lambda rec: hnsw, {"hnsw.faiss": lambda p: p.write_bytes(whole)}).exit_code == 0

    def escaping(p):  # a tile path that leads out of the dataset: the index's table is named, not the dataset's
        import pyarrow.parquet as pq
        t = pq.read_table(p)
        paths = t.column("path").to_pylist()
        pq.write_table(t.set_column(t.column_names.index("path"), "path", pa.array(["../../x.png"] + paths[1:])), p)

    r = forged("path", files={"tiles.parquet": escaping})
    _one_line_refusal(r, 1, f"{tmp_path / 'path' / 'tiles.parquet'}: tile path '../../x.png' climbs out")

    def text_bounds(p):  # a tile table whose bounds are text: its declared types (tables/reports.py) are checked
        import pyarrow.parquet as pq
        t = pq.read_table(p)
        pq.write_table(t.set_column(t.column_names.index("minx"), "minx", t.column("minx").cast(pa.string())), p)

    _one_line_refusal(forged("types", files={"tiles.parquet": text_bounds}), 1,
                      "tiles.parquet: column minx is string, the format says double")


def test_photos_and_options_locate_cannot_use(built, tmp_path):
    """#37 item 14: a FIFO as a photo, --radius with nothing to centre it on."""
    import os

    os.mkfifo(tmp_path / "pipe.jpg")
    r = invoke("-q", "locate", built["index"], tmp_path / "pipe.jpg", "--out", tmp_path / "fx")
    _one_line_refusal(r, 1, "pipe.jpg: not a regular file (a FIFO, socket or device)")
    r = invoke("-q", "locate", built["index"], built["photos"] / "P1.JPG", "--out", tmp_path / "fx", "--radius", "300")
    _one_line_refusal(r, 2, "--radius 300: metres around --near LAT,LON")


def test_a_refused_index_out_leaves_nothing_in_the_folder(built, tmp_path):
    """#54 item 6: the refusal came after the writer lock, whose file stayed in a folder that was not the index's."""
    report = tmp_path / "report"
    report.mkdir()
    (report / "metrics.json").write_text("{}\n")  # another kind's folder
    r = invoke("-q", "index", built["ds"], *MODEL, "--out", report)
    assert r.exit_code == 2 and "holds a report" in r.output
    assert sorted(p.name for p in report.iterdir()) == ["metrics.json"]
