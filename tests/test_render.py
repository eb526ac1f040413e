"""Renderer geometry against an independent camera implementation (scipy rotations) and the footprint."""

import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from gtauav_build.geo.camera import Intrinsics, intrinsics_from_fov
from gtauav_build.geo.footprint import footprints
from gtauav_build.synth.render import Texture, _ground_extent, _level_thresholds, _median_level, render_view, texture_level
from gtauav_build.synth.style import STYLES, apply_style

from .conftest import invoke, smooth_rgb, write_geotiff

RES = 0.5
X0, Y0 = 1000.0, 5000.0


def independent_ground(pose, u, v):
    """Ray/ground intersection written separately: R = Rz(-yaw) Ry(roll) Rx(pitch) R0 with scipy."""
    r0 = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    r = (Rotation.from_euler("z", -pose["yaw"], degrees=True) * Rotation.from_euler("y", pose["roll"], degrees=True)
         * Rotation.from_euler("x", pose["pitch"], degrees=True)).as_matrix() @ r0
    ray = np.stack([(u - pose["cx"]) / pose["fx"], (v - pose["cy"]) / pose["fy"], np.ones_like(u)], -1) @ r.T
    t = -pose["alt"] / ray[..., 2]
    return pose["x"] + t * ray[..., 0], pose["y"] + t * ray[..., 1]


def coordinate_texture(w=2000, h=2000):
    """A float texture whose pixel holds its own (col, row): rendering it reveals where each pixel sampled."""
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.dstack([cols, rows, np.zeros_like(cols)])
    return Texture([img], X0, Y0, RES, RES, (X0, Y0 - h * RES, X0 + w * RES, Y0))


def make_pose(x, y, alt, roll, pitch, yaw, w=160, h=120, hfov=60.0, vfov=46.8):
    fx, fy, cx, cy = intrinsics_from_fov(hfov, vfov, w, h)
    return dict(x=x, y=y, alt=alt, roll=roll, pitch=pitch, yaw=yaw, fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy))


@pytest.mark.parametrize("seed", range(6))
def test_rendered_pixels_sample_where_the_camera_looks(seed):
    rng = np.random.default_rng(seed)
    pose = make_pose(X0 + 500, Y0 - 500, rng.uniform(30, 60), rng.uniform(-10, 10), rng.uniform(-100, -80),
                     rng.uniform(-180, 180))
    img = render_view(coordinate_texture(), pose, 160, 120)
    v, u = np.mgrid[0:120, 0:160] + 0.5
    gx, gy = independent_ground(pose, u, v)
    col = (gx - X0) / RES - 0.5
    row = (Y0 - gy) / RES - 0.5
    # OpenCV remaps with 1/32-pixel weights: sub-pixel agreement
    assert np.abs(img[..., 0] - col).max() < 1 / 16
    assert np.abs(img[..., 1] - row).max() < 1 / 16


@pytest.mark.parametrize("seed", range(4))
def test_view_corners_land_on_the_pair_footprint(seed):
    rng = np.random.default_rng(10 + seed)
    w, h = 160, 120
    pose = make_pose(X0 + 500, Y0 - 500, rng.uniform(30, 60), rng.uniform(-10, 10), rng.uniform(-100, -80),
                     rng.uniform(-180, 180), w, h)
    img = render_view(coordinate_texture(), pose, w, h)
    fp = footprints([pose["x"]], [pose["y"]], [pose["alt"]], [pose["roll"]], [pose["pitch"]], [pose["yaw"]],
                    Intrinsics(pose["fx"], pose["fy"], pose["cx"], pose["cy"], w, h), 1e6).corners[0]
    poly = shapely.Polygon(fp)
    corner_px = [(0, 0), (0, w - 1), (h - 1, w - 1), (h - 1, 0)]  # TL, TR, BR, BL pixels
    for k, (r, c) in enumerate(corner_px):
        gx = X0 + (img[r, c, 0] + 0.5) * RES
        gy = Y0 - (img[r, c, 1] + 0.5) * RES
        assert poly.buffer(1e-6).contains(shapely.Point(gx, gy))
        # the pixel centre is half a view pixel in from the footprint corner
        near = max(np.linalg.norm(fp[(k + 1) % 4] - fp[k]) / w, np.linalg.norm(fp[(k + 3) % 4] - fp[k]) / h)
        assert math.dist((gx, gy), fp[k]) < 1.5 * near


def test_nadir_view_at_mosaic_resolution_is_the_rotated_window():
    rgb = smooth_rgb(600, 600, seed=8)
    tex = Texture([rgb], X0, Y0, RES, RES, (X0, Y0 - 300, X0 + 300, Y0))
    w, h, hfov = 200, 150, 60.0
    alt = RES * w / (2 * math.tan(math.radians(hfov / 2)))  # one view pixel = one mosaic pixel
    vfov = math.degrees(2 * math.atan(h * RES / (2 * alt)))
    yaw = 30.0
    pose = make_pose(X0 + 150, Y0 - 150, alt, 0.0, -90.0, yaw, w, h, hfov, vfov)
    got = render_view(tex, pose, w, h).astype(np.float64)
    # independent: view pixel (u, v) is (u - W/2, H/2 - v) metres east/north of the camera, turned clockwise by yaw
    v, u = np.mgrid[0:h, 0:w] + 0.5
    e, n = (u - w / 2) * RES, (h / 2 - v) * RES
    a = math.radians(yaw)
    gx = pose["x"] + e * math.cos(a) + n * math.sin(a)
    gy = pose["y"] - e * math.sin(a) + n * math.cos(a)
    col, row = (gx - X0) / RES - 0.5, (Y0 - gy) / RES - 0.5
    ref = np.stack([map_coordinates(rgb[..., c].astype(np.float64), [row, col], order=1) for c in range(3)], -1)
    diff = np.abs(got - ref)
    assert diff.mean() < 0.3 and diff.max() <= 3.0  # OpenCV's 1/32-pixel weights and uint8 rounding


def test_render_cli_writes_skips_and_refuses(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(400, 400), x0=X0, y0=Y0, res=(1.0, 1.0))
    poses = tmp_path / "p.csv"
    poses.write_text(
        "image,x,y,alt,roll,pitch,yaw,hfov,vfov,width,height\n"
        "a.png,1200,4800,60,0,-90,0,60,46.8,64,48\n"
        "b.png,1200,4800,80,3,-85,45,60,46.8,64,48\n"
        "c.png,1390,4800,80,0,-90,0,60,46.8,64,48\n"  # reaches past the east edge
    )
    ds = tmp_path / "ds"
    r = invoke(*["-q", "render", str(ds), "--mosaic", str(src), "--poses", str(poses), "--style", "mild"])
    assert r.exit_code == 0, r.output
    imgs = ds / "drone" / "images"
    assert sorted(p.name for p in imgs.iterdir()) == ["a.png", "b.png"]
    before = (imgs / "a.png").stat().st_mtime_ns
    r = invoke(*["-q", "render", str(ds), "--mosaic", str(src), "--poses", str(poses), "--style", "mild"])
    assert (imgs / "a.png").stat().st_mtime_ns == before  # finished images are skipped
    r = invoke(*["render", str(ds), "--mosaic", str(src), "--poses", str(poses), "--size", "0x10"])
    assert r.exit_code == 2 and "at least 1 pixel" in r.output
    r = invoke(*["render", str(ds), "--mosaic", str(tmp_path / "nope.tif"), "--poses", str(poses)])
    assert r.exit_code == 1 and "not found" in r.output
    from pyarrow import csv

    rejects = csv.read_csv(ds / "drone" / "render_rejects.csv").to_pylist()
    assert [x["image"] for x in rejects] == ["c.png"] and rejects[0]["reason"]


def test_render_redraws_what_changed_and_pair_refuses_views_of_other_poses(tmp_path):
    """#24 item 1: views record the pose and settings that drew them; a rerun redraws what changed, keeps
    what did not and never draws over a file it did not draw; pair refuses a view of another pose."""
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(400, 400), x0=X0, y0=Y0, res=(1.0, 1.0))
    ds = tmp_path / "ds"
    assert invoke(*["-q", "tile", str(src), str(ds), "--zooms", "1-3", "--tile-size", "64"]).exit_code == 0
    head = "image,x,y,alt,roll,pitch,yaw,hfov,vfov,width,height\n"
    first, moved = tmp_path / "first.csv", tmp_path / "moved.csv"
    first.write_text(head + "a.png,1200,4800,60,0,-90,0,60,46.8,64,48\nb.png,1150,4750,60,0,-90,10,60,46.8,64,48\n")
    moved.write_text(head + "a.png,1200,4800,60,0,-90,0,60,46.8,64,48\nb.png,1250,4700,70,0,-90,80,60,46.8,64,48\n")
    imgs = ds / "drone" / "images"

    def render(poses, *more):
        r = invoke(*["render", str(ds), "--mosaic", str(src), "--poses", str(poses), *more])
        assert r.exit_code == 0, r.output
        return r.output, {n: (imgs / n).stat().st_mtime_ns for n in ("a.png", "b.png")}

    _, t0 = render(first)
    out, t1 = render(first)
    assert t1 == t0 and "rendered 0, kept 2" in out
    out, t2 = render(moved)  # b's pose changed: only b is drawn again
    assert t2["a.png"] == t0["a.png"] and t2["b.png"] != t0["b.png"] and "rendered 1 (1 redrawn" in out
    out, t3 = render(moved, "--style", "strong")  # other settings: both
    assert t3["a.png"] != t2["a.png"] and t3["b.png"] != t2["b.png"] and "rendered 2 (2 redrawn" in out
    r = invoke(*["pair", str(ds), "--poses", str(first)])  # b.png shows moved's pose, not first's
    assert r.exit_code == 0, r.output
    rejects = pq.read_table(ds / "rejects.parquet").to_pylist()
    assert [x["image"] for x in rejects] == ["b.png"] and "rendered from another pose" in rejects[0]["reason"]
    assert pq.read_table(ds / "queries.parquet").column("image").to_pylist() == ["a.png"]
    from gtauav_build.quality.validate import validate

    assert invoke(*["-q", "pair", str(ds), "--poses", str(moved), "--overwrite"]).exit_code == 0
    assert not [f for f in validate(ds, decode=False).errors if "another pose" in f.message]
    render(first, "--style", "strong")  # b drawn again from first's pose, after pairing with moved's
    errors = [f for f in validate(ds, decode=False).errors if "another pose" in f.message]
    assert len(errors) == 1 and errors[0].ids == ["b.png"]
    render(moved, "--style", "strong")
    # a file render did not draw (a photo copied in) is kept, whatever the poses, and counted
    photo = cv2.imread(str(imgs / "a.png"))
    (imgs / "a.png").unlink()
    cv2.imwrite(str(imgs / "a.png"), photo[::-1])
    pq.write_table(pq.read_table(ds / "drone" / "renders.parquet").slice(1), ds / "drone" / "renders.parquet")
    out, t4 = render(first, "--style", "strong")
    assert "rendered 1 (1 redrawn" in out and "(1 without a render record)" in out
    assert np.array_equal(cv2.imread(str(imgs / "a.png")), photo[::-1])
    # a run killed after writing a view but before recording it: the journal's pending line redraws it
    (ds / "drone" / "renders.journal.jsonl").write_text('{"pending": ["b.png"]}\n{"image": "b.pn')
    out, t5 = render(first, "--style", "strong")
    assert t5["b.png"] != t4["b.png"] and "rendered 1 (1 redrawn" in out
    assert not (ds / "drone" / "renders.journal.jsonl").exists()


def test_render_takes_lonlat_poses_and_fails_when_nothing_renders(tmp_path):
    from pyproj import Transformer

    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(400, 400), x0=X0, y0=Y0, res=(1.0, 1.0))  # EPSG:32633
    lon, lat = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True).transform(1200.0, 4800.0)
    head = "image,{},alt,roll,pitch,yaw,hfov,vfov,width,height\n"
    (tmp_path / "xy.csv").write_text(head.format("x,y") + "a.png,1200,4800,60,0,-90,30,60,46.8,64,48\n")
    (tmp_path / "ll.csv").write_text(head.format("lat,lon") + f"a.png,{lat!r},{lon!r},60,0,-90,30,60,46.8,64,48\n")
    for name in ("xy", "ll"):
        r = invoke(*["-q", "render", str(tmp_path / name), "--mosaic", str(src),
                                     "--poses", str(tmp_path / f"{name}.csv")])
        assert r.exit_code == 0, r.output
    a, b = (cv2.imread(str(tmp_path / n / "drone" / "images" / "a.png")).astype(int) for n in ("xy", "ll"))
    assert np.abs(a - b).max() <= 1  # the same view, whichever way the position was given
    (tmp_path / "off.csv").write_text(head.format("x,y") + "c.png,1390,4800,80,0,-90,0,60,46.8,64,48\n"
                                      "d.png,1200,4800,nan,0,-90,0,60,46.8,64,48\n")
    r = invoke(*["render", str(tmp_path / "off"), "--mosaic", str(src), "--poses", str(tmp_path / "off.csv")])
    assert r.exit_code == 1 and "no view rendered: 1 pose rows refused, 1 views failed" in r.output
    assert "render_rejects.csv" in r.output


def _numpy_style(img, p, seed):
    """The style's steps in numpy's float32 arithmetic, one array pass each: the reference apply_style's compiled
    passes must give byte for byte."""
    rng = np.random.default_rng(seed)
    out = img.astype(np.float32)
    out *= 1.0 + rng.uniform(-p["exposure"], p["exposure"])
    out *= 1.0 + rng.uniform(-p["colour"], p["colour"], size=3)
    h, w = out.shape[:2]
    field = cv2.resize(rng.uniform(0, 1, (4, 4)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    out *= (1.0 - p["shadows"] * np.clip(field, 0, 1))[..., None]
    haze = rng.uniform(0, p["haze"])
    out = out * (1 - haze) + 210.0 * haze
    sigma = rng.uniform(0, p["blur"])
    if sigma > 0.05:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    out += rng.normal(0, p["noise"], out.shape)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def test_styles_are_seeded_and_numpys_float32_steps_to_the_byte():
    img = smooth_rgb(48, 64)
    a, b, c = apply_style(img, "mild", 1), apply_style(img, "mild", 1), apply_style(img, "mild", 2)
    assert (a == b).all() and not (a == c).all()
    assert (apply_style(img, "none", 1) == img).all()
    # the noise drawn inside the compiled pass is numpy's rng.normal over the whole image, with and without the blur
    # (seed 33's sigma, its 22nd draw, is under 0.05)
    tall = np.random.default_rng(0).integers(0, 256, (293, 50, 3), dtype=np.uint8)
    for style, seed in [("mild", 1), ("strong", 2), ("mild", 33)]:
        assert np.array_equal(apply_style(tall, style, seed), _numpy_style(tall, STYLES[style], seed)), (style, seed)
    assert np.random.default_rng(33).random(22)[21] * STYLES["mild"]["blur"] <= 0.05


def _level_by_sorting(g, res, levels):
    """The texture level from numpy's median of every neighbour spacing: the reference render's counts must meet."""
    right, down = g[:, 1:] - g[:, :-1], g[1:] - g[:-1]
    spacing = np.concatenate([np.sqrt((right ** 2).sum(-1)).ravel(), np.sqrt((down ** 2).sum(-1)).ravel()])
    return texture_level(float(np.median(spacing)), res, levels)


def test_texture_level_from_counts_is_numpys_median_to_the_threshold():
    res, levels = 0.05, 6
    th = _level_thresholds(res, levels)
    assert texture_level(th[2], res, levels) == 3 and texture_level(np.nextafter(th[2], 0), res, levels) == 2
    rng = np.random.default_rng(4)
    cases = []
    for _ in range(400):  # spacings drawn from the thresholds themselves, a step either side, and anywhere
        h, w = rng.integers(2, 7, 2)
        pick = np.concatenate([th, np.nextafter(th, 0), np.nextafter(th, 1), rng.uniform(0, 4, 4)])
        cases.append(np.stack([np.cumsum(rng.choice(pick, (h, w)), 1), np.cumsum(rng.choice(pick, (h, w)), 0)], -1))
    # an even count whose middle pair straddles a threshold (0.1): their mean decides
    cases.append(np.array([[[0.0, 0.0], [0.08, 0.0]], [[0.0, 0.11], [0.08, 0.11]]]))
    cases.append(np.array([[[0.0, 0.0], [0.09, 0.0]], [[0.0, 0.1125], [0.09, 0.1125]]]))
    for g in cases:
        finite, *_, count, below, above = _ground_extent(np.ascontiguousarray(g), th)
        assert finite and _median_level(count, below, above, res, levels) == _level_by_sorting(g, res, levels)
    assert [_level_by_sorting(g, res, levels) for g in cases[-2:]] == [0, 1]


def test_synth_poses_layouts_keep_footprints_inside(tmp_path):
    from gtauav_build.synth.poses import PoseRanges, sample_flight_lines, sample_poses

    bounds = (0.0, 0.0, 3000.0, 2000.0)
    ranges = PoseRanges(alt=(80, 300))
    fx, fy, cx, cy = intrinsics_from_fov(ranges.hfov, ranges.vfov, ranges.width, ranges.height)
    for p in (sample_poses(bounds, 300, seed=1, ranges=ranges), sample_flight_lines(bounds, 300, seed=1, ranges=ranges)):
        assert len(p["x"]) == 300
        c = footprints(p["x"], p["y"], p["alt"], p["roll"], p["pitch"], p["yaw"], Intrinsics(fx, fy, cx, cy,
                       ranges.width, ranges.height), 1e7).corners
        assert c[..., 0].min() >= 0 and c[..., 0].max() <= 3000 and c[..., 1].min() >= 0 and c[..., 1].max() <= 2000
        assert p["alt"].min() >= 80 * 0.95 and p["alt"].max() <= 300 * 1.05  # lines jitter altitude by 1%
        assert -100 <= p["pitch"].min() and p["pitch"].max() <= -80
    lines = sample_flight_lines(bounds, 300, seed=1, ranges=ranges)
    # along a line consecutive views step forward by 40% of the footprint length at 60% overlap
    step = np.hypot(np.diff(lines["x"]), np.diff(lines["y"]))
    expected = 0.4 * 2 * lines["alt"][:-1] * np.tan(np.radians(ranges.vfov / 2))
    same_line = np.abs(step - expected) < 0.05 * expected
    assert same_line.mean() > 0.7
    a = sample_flight_lines(bounds, 50, seed=3, ranges=ranges)
    b = sample_flight_lines(bounds, 50, seed=3, ranges=ranges)
    assert all((a[k] == b[k]).all() for k in ("x", "y", "yaw"))
    r = invoke(*["synth", "poses", "--mosaic", str(tmp_path / "none.tif"), "--n", "5", "--out",
                                 str(tmp_path / "p.csv"), "--layout", "lines"])
    assert r.exit_code == 2  # the mosaic does not exist


def test_render_never_writes_outside_the_dataset(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(400, 400), x0=X0, y0=Y0, res=(1.0, 1.0))
    victim = tmp_path / "outside"
    victim.mkdir()
    (victim / "keep.png").write_bytes(b"precious")
    ds = tmp_path / "ds"
    (ds / "drone" / "images").mkdir(parents=True)
    (ds / "drone" / "images" / "link").symlink_to(victim, target_is_directory=True)
    poses = tmp_path / "p.csv"
    row = ",1200,4800,60,0,-90,0,60,46.8,64,48\n"
    poses.write_text("image,x,y,alt,roll,pitch,yaw,hfov,vfov,width,height\n"
                     + "".join(n + row for n in ("../../../outside/keep.png", str(victim / "abs.png"),
                                                 "link/new.png", "ok.png"))
                     + "huge.png,1200,4800,60,0,-90,0,60,46.8,3000000000,48\n")
    r = invoke(*["-q", "render", str(ds), "--mosaic", str(src), "--poses", str(poses), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert (victim / "keep.png").read_bytes() == b"precious" and sorted(p.name for p in victim.iterdir()) == ["keep.png"]
    assert (ds / "drone" / "images" / "ok.png").exists()
    from pyarrow import csv

    reasons = {x["image"]: x["reason"] for x in csv.read_csv(ds / "drone" / "render_rejects.csv").to_pylist()}
    assert "climbs out of the dataset" in reasons["../../../outside/keep.png"]
    assert "absolute path" in reasons[str(victim / "abs.png")]
    assert "leads outside" in reasons["link/new.png"]
    assert "width 3e+09 exceeds 100,000 pixels" in reasons["huge.png"]
