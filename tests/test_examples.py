"""examples/ run as a researcher would run them, on small inputs made here."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL.TiffImagePlugin import IFDRational as R

from gtauav_build.geo.camera import intrinsics_from_fov
from gtauav_build.synth.mosaic import write_mosaic
from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses_csv
from gtauav_build.synth.render import Texture, render_view
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke
from .test_photos import write_photo

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args) -> str:
    r = subprocess.run([sys.executable, str(EXAMPLES / name), *map(str, args)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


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
    out = run_example("benchmark_from_photos.py", mosaic, photos, ds, "--zooms", "1,2")
    assert "photos with a pose: 4, refused: 0" in out
    q = {r["query_id"]: r for r in pq.read_table(ds / "queries.parquet").to_pylist()}
    assert set(q) == set(truth)
    for qid, (x, y, alt, yaw) in truth.items():
        r = q[qid]
        assert math.hypot(r["cam_x"] - x, r["cam_y"] - y) < 0.05  # EXIF DMS to 1e-4 arc-seconds: millimetres
        assert r["alt"] == pytest.approx(alt) and r["yaw"] == pytest.approx(yaw)
        assert r["hfov"] == pytest.approx(hfov, abs=1e-6) and (ds / "drone" / "images" / r["image"]).is_file()
    pairs = pq.read_table(ds / "pairs.parquet").to_pylist()
    assert {p["query_id"] for p in pairs if p["label"] == "positive"} == set(truth)


def test_score_embeddings_with_the_python_api(tmp_path):
    mosaic = write_mosaic(tmp_path / "world.tif", size=1024, gsd=0.5, seed=4)
    ds = tmp_path / "ds"
    assert invoke("-q", "tile", mosaic, ds, "--zooms", "1-2", "--offset", "0", "--offset", "128").exit_code == 0
    poses = tmp_path / "poses.csv"
    write_poses_csv(poses, sample_poses((500000, 4499488, 500512, 4500000), 80, seed=3,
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
