"""examples/ run as a researcher would run them, on small inputs made here."""

from __future__ import annotations

import contextlib
import io
import math
import re
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL.TiffImagePlugin import IFDRational as R

from gtauav_build.geo.camera import intrinsics_from_fov
from gtauav_build.synth.mosaic import write_mosaic
from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
from gtauav_build.synth.render import Texture, render_view
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke
from .test_photos import write_photo

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args) -> str:
    """examples/NAME run as `python examples/NAME ARGS` runs it (its own globals, __name__ "__main__", sys.argv),
    in this process: a fresh one would import torch again, ~6 s each (the refusal in
    test_benchmark_from_dji_photos runs in a fresh one). Returns its stdout."""
    out, argv = io.StringIO(), sys.argv
    sys.argv = [str(EXAMPLES / name), *map(str, args)]
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    except SystemExit as exc:
        assert exc.code in (None, 0), exc.code
    finally:
        sys.argv = argv
    return out.getvalue()


def test_benchmark_from_dji_photos(tmp_path):
    """Photos rendered at known poses, written as a consumer DJI camera writes them (GPS in EXIF, gimbal and
    relative altitude in XMP, 35 mm-equivalent focal length): the dataset puts each camera where it was."""
    from pyproj import Transformer

    mosaic = write_mosaic(tmp_path / "world.tif", size=1024, gsd=0.5, seed=2)  # EPSG:32633, NW corner (500000, 4500000)
    with open_mosaic(mosaic) as m:
        tex = Texture.from_mosaic(m)
    to_ll = Transformer.from_crs(32633, 4326, always_xy=True)
    w, h, f35 = 400, 300, 24  # 4:3: hfov from the 35 mm equivalent across the diagonal
    f_px = f35 * math.hypot(w, h) / math.hypot(36, 24)  # the 35 mm frame's diagonal spans the photo's
    hfov = 2 * math.degrees(math.atan(w / 2 / f_px))
    vfov = 2 * math.degrees(math.atan(h / 2 / f_px))
    fx, fy, cx, cy = intrinsics_from_fov(hfov, vfov, w, h)
    photos = tmp_path / "flight"
    photos.mkdir()
    truth = {}
    for k, (east, south, yaw) in enumerate([(150, 150, 0.0), (300, 200, 90.0), (200, 350, -45.0), (350, 330, 170.0)]):
        x, y, alt, pitch = 500000.0 + east, 4500000.0 - south, 100.0 + 10 * k, -90.0
        pose = dict(x=x, y=y, alt=alt, roll=0.0, pitch=pitch, yaw=yaw, fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy))
        lon, lat = to_ll.transform(x, y)
        name = f"DJI_{k + 1:04d}.JPG"
        write_photo(photos / name, (w, h), pixels=render_view(tex, pose, w, h), gps=(lat, lon, 300.0 + alt),
                    camera={0xA405: f35, 0x920A: R(361, 100)},
                    xmp={"RelativeAltitude": f"+{alt:.2f}", "GimbalPitchDegree": f"{pitch:+.2f}",
                         "GimbalYawDegree": f"{yaw:+.2f}", "GimbalRollDegree": "+0.00"}, model="FC6310")
        truth[Path(name).stem] = (x, y, alt, yaw)
    ds = tmp_path / "ds"
    out = run_example("benchmark_from_photos.py", mosaic, photos, ds, "--img-size", "64")
    assert "photos with a pose: 4, refused: 0" in out
    q = {r["query_id"]: r for r in pq.read_table(ds / "queries.parquet").to_pylist()}
    assert set(q) == set(truth)
    for qid, (x, y, alt, yaw) in truth.items():
        r = q[qid]
        assert math.hypot(r["cam_x"] - x, r["cam_y"] - y) < 0.05  # EXIF DMS to 1e-4 arc-seconds: millimetres
        assert r["alt"] == pytest.approx(alt) and r["yaw"] == pytest.approx(yaw)
        assert r["hfov"] == pytest.approx(hfov, abs=1e-6) and (ds / "drone" / "images" / r["image"]).is_file()
        assert (ds / "drone" / "images" / r["image"]).stat().st_ino == (photos / r["image"]).stat().st_ino  # hard link
        assert r["split"] == "test"  # every photo scored
    pairs = pq.read_table(ds / "pairs.parquet").to_pylist()
    with_positive = {p["query_id"] for p in pairs if p["label"] == "positive"}
    assert len(with_positive) >= 3  # the levels auto picked serve the photos (docs/tiling.md: all but a few)
    assert f"zero-shot: {len(with_positive)} photos scored" in out
    # an existing dataset is not replaced without --overwrite
    r = subprocess.run([sys.executable, str(EXAMPLES / "benchmark_from_photos.py"), str(mosaic), str(photos), str(ds)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 1 and "--overwrite" in r.stderr


def test_score_embeddings_with_the_python_api(tmp_path):
    mosaic = write_mosaic(tmp_path / "world.tif", size=1024, gsd=0.5, seed=4)
    ds = tmp_path / "ds"
    assert invoke("-q", "tile", mosaic, ds, "--zooms", "1-2", "--offset", "0", "--offset", "128").exit_code == 0
    poses = tmp_path / "poses.csv"
    write_poses(poses, sample_poses((500000, 4499488, 500512, 4500000), 80, seed=3,
                                        ranges=PoseRanges(alt=(90, 140), width=160, height=120)))
    assert invoke("-q", "render", ds, "--mosaic", mosaic, "--poses", poses).exit_code == 0
    out = run_example("score_embeddings.py", ds, poses)
    m = re.search(r"(\d+) queries, (\d+) tiles: R@1 ([\d.]+)%", out)
    assert m, out
    # the queries scored: the test split's queries with a positive, counted from the tables
    qs = pq.read_table(ds / "queries.parquet").to_pylist()
    pos = {p["query_id"] for p in pq.read_table(ds / "pairs.parquet").to_pylist() if p["label"] == "positive"}
    assert int(m.group(1)) == sum(q["split"] == "test" and q["query_id"] in pos for q in qs)
    assert int(m.group(2)) == pq.read_table(ds / "tiles.parquet").num_rows
    assert 0.0 <= float(m.group(3)) <= 100.0
    np.testing.assert_equal(len(list((ds / "drone" / "images").iterdir())), len(qs))


@pytest.mark.slow
def test_train_and_score_on_a_gta_uav_layout(small_dataset, tmp_path):
    """A folder in the release's layout (meta files from `export game4loc`, satellite/ and drone/ beside them)
    is imported, scored zero-shot, fine-tuned and scored again; the counts are the meta files' own."""
    import json

    root = tmp_path / "GTA-UAV"
    assert invoke("-q", "export", "game4loc", small_dataset, "--out", root).exit_code == 0
    (root / "satellite").symlink_to(small_dataset / "satellite", target_is_directory=True)
    (root / "drone").symlink_to(small_dataset / "drone", target_is_directory=True)
    out = run_example("train_on_gta_uav.py", root, tmp_path / "work", "--img-size", 64, "--batch-size", 16,
                      "--steps", 20)
    meta = {s: json.loads((root / f"same-area-drone2sate-{s}.json").read_text()) for s in ("train", "test")}
    n_tiles = len(list((small_dataset / "satellite").iterdir()))
    n_pairs = sum(len(e["pair_pos_semipos_sate_img_list"]) for s in meta.values() for e in s)
    assert f"imported {n_tiles} tiles, {len(meta['train']) + len(meta['test'])} drone images, {n_pairs} pairs" in out
    scored = sum(bool(e["pair_pos_sate_img_list"]) for e in meta["test"])  # test queries with a positive
    for name in ("zero-shot", "fine-tuned"):
        m = re.search(rf"{name}: (\d+) queries, (\d+) tiles: R@1 ([\d.]+)%", out)
        assert m and int(m.group(1)) == scored and int(m.group(2)) == n_tiles, out
    steps = int(re.search(r"fine-tuned (\d+) steps", out).group(1))
    report = json.loads((tmp_path / "work" / "fine-tuned" / "metrics.json").read_text())
    assert steps > 0 and report["model"]["checkpoint"].endswith("last.pt")
    assert report["model"]["init"]["kind"] == "packaged"  # the fine-tune started from the ImageNet weights


@pytest.mark.slow
def test_a_multi_map_visloc_benchmark(tmp_path):
    """The release's layout (tests/test_visloc.py writes it the way UAV-VisLoc ships it); test flight 03:
    its queries are the test split, its tiles the gallery, each map in its own UTM zone."""
    from .test_visloc import make_release

    root = make_release(tmp_path / "UAV-VisLoc")
    out = run_example("visloc_benchmark.py", root, tmp_path / "work", "--test-maps", "03", "--img-size", 64)
    ds = tmp_path / "work" / "dataset"
    q = pq.read_table(ds / "queries.parquet").to_pylist()
    tiles = pq.read_table(ds / "tiles.parquet").to_pylist()
    assert {r["map"] for r in q if r["split"] == "test"} == {"03"}
    for name in sorted({r["map"] for r in tiles}):
        n_test = sum(r["map"] == name and r["split"] == "test" for r in q)
        n_train = sum(r["map"] == name and r["split"] == "train" for r in q)
        n_tiles = sum(r["map"] == name for r in tiles)
        assert re.search(rf"map {name}: {n_tiles} tiles, {n_train} train and {n_test} test queries, "
                         r"tiled in WGS 84 / UTM zone \d+N", out), out
    pos = {p["query_id"] for p in pq.read_table(ds / "pairs.parquet").to_pylist() if p["label"] == "positive"}
    m = re.search(r"zero-shot: (\d+) queries, (\d+) tiles: R@1 ([\d.]+)%.*Dis@1 ([\d.]+) m", out)
    assert m, out
    assert int(m.group(1)) == sum(r["split"] == "test" and r["query_id"] in pos for r in q)
    assert int(m.group(2)) == sum(r["map"] == "03" for r in tiles)
