"""gtauav tile end to end on tiny seeded GeoTIFFs, checked against independent resampling."""

import json
import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from gtauav_build.tiles.pyramid import TileOptions, build_pyramid
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke, smooth_rgb, write_geotiff

T = 64


def run_tile(src, dataset, **kw):
    opts = TileOptions(**{"tile_size": T, **kw})
    with open_mosaic(src) as m:
        return build_pyramid(m, dataset, opts)


def read_tile(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    rgb = img[..., 2::-1] if img.ndim == 3 else img
    alpha = img[..., 3] / 255.0 if img.shape[-1] == 4 else np.ones(img.shape[:2])
    return rgb.astype(np.float64), alpha


def overlap_matrix(n_out, n_in, scale):
    """W[j, k] = overlap of output pixel j's interval [j*s, (j+1)*s) with source pixel [k, k+1)."""
    j = np.arange(n_out)[:, None]
    k = np.arange(n_in)[None, :]
    return np.clip(np.minimum((j + 1) * scale, k + 1) - np.maximum(j * scale, k), 0, None)


def reference_level(rgb, scale_y, scale_x, rows, cols):
    """Area-averaged level raster, premultiplied by coverage (independent dense formulation)."""
    wy = overlap_matrix(rows, rgb.shape[0], scale_y)
    wx = overlap_matrix(cols, rgb.shape[1], scale_x)
    cover = wy.sum(1)[:, None] * wx.sum(1)[None, :]
    colour = np.einsum("ik,klc,jl->ijc", wy, rgb.astype(np.float64), wx, optimize=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        colour = colour / cover[..., None]
    return colour, cover / (scale_x * scale_y)


@pytest.mark.parametrize("h,w", [(360, 512), (300, 200)])
def test_tiles_equal_independent_area_resampling(tmp_path, h, w):
    rgb = smooth_rgb(h, w, seed=3)
    src = write_geotiff(tmp_path / "m.tif", rgb, x0=1000.0, y0=5000.0, res=(1.0, 1.0))
    ds = tmp_path / "ds"
    zooms = [0, 1, 2] if w == 200 else [1, 2, 3]  # w=200 -> extent 300 m: fractional factors
    run_tile(src, ds, zooms=zooms, offsets=[0, 32])
    tiles = pq.read_table(ds / "tiles.parquet").to_pylist()
    extent = max(h, w) * 1.0
    checked = 0
    for zoom in zooms:
        g = extent / (T * 2**zoom)
        if g < 1:
            continue  # finer levels: see the interpolation test
        rows, cols = math.ceil(h / g - 1e-9), math.ceil(w / g - 1e-9)
        ref, cover = reference_level(rgb, g, g, rows, cols)
        for row in (t for t in tiles if t["zoom"] == zoom):
            o, x, y = row["offset"], row["x"], row["y"]
            got, alpha = read_tile(ds / row["path"])
            r0, c0 = o + y * T, o + x * T
            want = np.zeros((T, T, 3))
            want_a = np.zeros((T, T))
            sub = ref[r0 : r0 + T, c0 : c0 + T]
            want[: sub.shape[0], : sub.shape[1]] = sub
            want_a[: sub.shape[0], : sub.shape[1]] = cover[r0 : r0 + T, c0 : c0 + T]
            shown = want_a > 0.02
            # tolerance: 1 grey level (uint8 rounding at each 2x step) plus alpha quantisation
            assert np.abs(got[shown] - want[shown]).max() <= 1.5, (zoom, o, x, y)
            np.testing.assert_allclose(alpha, want_a, atol=1 / 255 + 1e-6)
            assert math.isclose(row["valid_fraction"], want_a.mean(), abs_tol=1e-5)
            # bounds exact in the mosaic's CRS
            assert row["minx"] == pytest.approx(1000.0 + (x * T + o) * g, abs=1e-9)
            assert row["maxy"] == pytest.approx(5000.0 - (y * T + o) * g, abs=1e-9)
            assert row["maxx"] - row["minx"] == pytest.approx(T * g, abs=1e-9)
            assert row["gsd"] == pytest.approx(g)
            checked += 1
    assert checked > 10


def test_finer_level_is_bilinear_interpolation(tmp_path):
    rgb = smooth_rgb(128, 128, seed=4)
    src = write_geotiff(tmp_path / "m.tif", rgb, res=(1.0, 1.0))
    ds = tmp_path / "ds"
    run_tile(src, ds, zooms=[2])  # 4 tiles of 64 px over 128 m: gsd 0.5 m, 2x finer than the source
    got = np.zeros((256, 256, 3))
    for x in range(4):
        for y in range(4):
            got[y * T : (y + 1) * T, x * T : (x + 1) * T] = read_tile(ds / "satellite" / f"2_0_{x}_{y}.png")[0]
    centres = (np.arange(256) + 0.5) * 0.5 - 0.5
    inner = (centres >= 0) & (centres <= 127)
    for c in range(3):
        along_x = np.array([np.interp(centres, np.arange(128), rgb[r, :, c]) for r in range(128)])
        ref = np.array([np.interp(centres, np.arange(128), along_x[:, j]) for j in range(256)]).T
        diff = np.abs(got[..., c] - ref)[np.ix_(inner, inner)]
        assert diff.max() <= 1.0


def test_edge_tiles_valid_fraction_and_nothing_empty(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(360, 512), res=(1.0, 1.0))
    ds = tmp_path / "ds"
    summary = run_tile(src, ds, zooms=[3], offsets=[0, 32])
    t = {(r["offset"], r["x"], r["y"]): r for r in pq.read_table(ds / "tiles.parquet").to_pylist()}
    assert t[(0, 0, 5)]["valid_fraction"] == pytest.approx(40 / 64)  # rows 320..360 of 320..384
    assert t[(32, 0, 5)]["valid_fraction"] == pytest.approx(8 / 64)  # rows 352..360 of 352..416
    assert t[(32, 7, 0)]["valid_fraction"] == pytest.approx(32 / 64)  # cols 480..512 of 480..544
    assert len(t) == summary.total == 8 * 6 + 8 * 6
    _, alpha = read_tile(ds / t[(0, 0, 5)]["path"])
    assert alpha[:40].min() == 1.0 and alpha[40:].max() == 0.0


def test_a_tile_size_that_is_no_power_of_two_keeps_coarse_levels_whole(tmp_path):
    """A 480 px mosaic in 60 px tiles: level 3 is the mosaic itself, level 0 one tile of it shrunk 8x. Every
    pixel of that tile lies on the mosaic, so it is whole; bands of 60 rows used to halve to 7.5 rows and pad
    an invalid row into the level once per band."""
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(480, 480), res=(1.0, 1.0))
    run_tile(src, tmp_path / "ds", zooms=[0, 1, 2, 3], tile_size=60)
    t = {(r["zoom"], r["x"], r["y"]): r for r in pq.read_table(tmp_path / "ds" / "tiles.parquet").to_pylist()}
    assert len(t) == 1 + 4 + 16 + 64 and all(r["valid_fraction"] == 1.0 for r in t.values())
    rgb, alpha = read_tile(tmp_path / "ds" / t[(0, 0, 0)]["path"])
    assert alpha is None or alpha.min() == 1.0
    ref = cv2.resize(smooth_rgb(480, 480), (60, 60), interpolation=cv2.INTER_AREA).astype(int)
    diff = np.abs(rgb.astype(int) - ref)
    assert diff.max() <= 2 and diff.mean() < 0.5  # an 8x8 area mean, up to three levels of uint8 rounding


def test_alpha_band_masks_and_empty_tiles_are_not_written(tmp_path):
    rgb = smooth_rgb(256, 256)
    alpha = np.full((256, 256), 255, np.uint8)
    alpha[:, 128:] = 0
    src = write_geotiff(tmp_path / "m.tif", rgb, res=(1.0, 1.0), alpha=alpha)
    ds = tmp_path / "ds"
    run_tile(src, ds, zooms=[2], offsets=[0, 32])
    names = sorted(p.name for p in (ds / "satellite").iterdir())
    xs0 = {int(n.split("_")[2]) for n in names if n.startswith("2_0_")}
    assert xs0 == {0, 1}
    # the offset grid's x=1 tile (cols 96..160) is half valid and carries that in its alpha channel
    got, a = read_tile(ds / "satellite" / "2_32_1_0.png")
    assert a[:, :32].min() == 1.0 and a[:, 32:].max() == 0.0


def test_nodata_value_masks(tmp_path):
    rgb = smooth_rgb(128, 128)
    rgb[:64] = 0
    src = write_geotiff(tmp_path / "m.tif", rgb, nodata=0)
    ds = tmp_path / "ds"
    run_tile(src, ds, zooms=[1])
    rows = pq.read_table(ds / "tiles.parquet").to_pylist()
    assert {(r["x"], r["y"]) for r in rows} == {(0, 1), (1, 1)}


def test_geoparquet_metadata_and_manifest(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(128, 128))
    ds = tmp_path / "ds"
    run_tile(src, ds, zooms=[0, 1])
    meta = json.loads(pq.read_schema(ds / "tiles.parquet").metadata[b"geo"])
    assert meta["primary_column"] == "geometry"
    assert meta["columns"]["geometry"]["encoding"] == "WKB"
    assert meta["columns"]["geometry"]["crs"]["id"]["code"] == 32633
    man = json.loads((ds / "dataset.json").read_text())
    assert man["tiles"]["status"] == "complete"
    assert man["tiles"]["arguments"]["zooms"] == [0, 1]
    assert man["tiles"]["grid"]["level0_extent"] == 128.0
    assert "UTM zone 33N" in man["crs_wkt"]


def file_stamps(ds):
    """Modification times of every file but the writer lock, which each command takes."""
    return {p: p.stat().st_mtime_ns for p in ds.rglob("*") if p.is_file() and not p.name.startswith(".gtauav.")}


def test_rerun_after_finish_changes_nothing(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(128, 128))
    ds = tmp_path / "ds"
    run_tile(src, ds, zooms=[0, 1])
    before = file_stamps(ds)
    s = run_tile(src, ds, zooms=[0, 1])
    assert s.up_to_date
    assert file_stamps(ds) == before


def test_resume_after_interruption(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(256, 256))
    clean, ds = tmp_path / "clean", tmp_path / "ds"
    run_tile(src, clean, zooms=[1, 2])
    run_tile(src, ds, zooms=[1, 2])
    # simulate a kill mid-way: table gone, status in progress, some tiles missing, a partial temporary
    (ds / "tiles.parquet").unlink()
    man = json.loads((ds / "dataset.json").read_text())
    man["tiles"]["status"] = "in-progress"
    (ds / "dataset.json").write_text(json.dumps(man))
    for p in sorted((ds / "satellite").iterdir())[::3]:
        p.unlink()
    (ds / "satellite" / "2_0_1_1.part-deadbeef.png").write_bytes(b"\x89PNG trunc")
    s = run_tile(src, ds, zooms=[1, 2])
    assert s.written > 0 and s.reused > 0
    assert sorted(p.name for p in (ds / "satellite").iterdir()) == sorted(p.name for p in (clean / "satellite").iterdir())
    for p in (clean / "satellite").iterdir():
        assert (ds / "satellite" / p.name).read_bytes() == p.read_bytes()
    a = pq.read_table(clean / "tiles.parquet").drop(["geometry"])
    b = pq.read_table(ds / "tiles.parquet").drop(["geometry"])
    assert a.equals(b)


# ---- the command line -------------------------------------------------------------------------


def test_cli_version_and_help():
    r = invoke("--version")
    assert r.exit_code == 0 and "0.1.0" in r.output
    r = invoke("tile", "--help")
    assert r.exit_code == 0 and "--zooms" in r.output and "Examples" in r.output


def test_cli_tiles_plain_png_with_bounds(tmp_path):
    png = tmp_path / "map.png"
    cv2.imwrite(str(png), smooth_rgb(200, 400)[..., ::-1])
    ds = tmp_path / "ds"
    r = invoke("-q", "tile", png, ds, "--bounds", 0, 0, 800, 400, "--zooms", "1-2", "--tile-size", 64)
    assert r.exit_code == 0, r.output
    rows = pq.read_table(ds / "tiles.parquet").to_pylist()
    # extent 800 m; zoom 1 tiles are 400 m wide: two columns, one row
    z1 = sorted((t["x"], t["y"], t["minx"], t["maxy"]) for t in rows if t["zoom"] == 1)
    assert z1 == [(0, 0, 0.0, 400.0), (1, 0, 400.0, 400.0)]
    meta = json.loads(pq.read_schema(ds / "tiles.parquet").metadata[b"geo"])
    assert meta["columns"]["geometry"]["crs"] is None  # local metric frame


@pytest.mark.parametrize(
    "args,needle",
    [
        (["{missing}", "{ds}"], "not found"),
        (["{garbage}", "{ds}"], "not a readable image"),
        (["{png}", "{ds}"], "--bounds"),
        (["{tif}", "{ds}", "--zooms", "5-3"], "empty"),
        (["{tif}", "{ds}", "--offset", "300"], "--offset 300"),
        (["{geo}", "{ds}"], "geographic"),
        (["{tif}", "{ds}", "--crs", "EPSG:32634"], "does not match"),
    ],
)
def test_cli_bad_input_one_line_error_and_nothing_written(tmp_path, args, needle):
    paths = {
        "missing": tmp_path / "nope.tif",
        "garbage": tmp_path / "garbage.tif",
        "png": tmp_path / "plain.png",
        "tif": write_geotiff(tmp_path / "m.tif", smooth_rgb(64, 64)),
        "geo": write_geotiff(tmp_path / "g.tif", smooth_rgb(64, 64), x0=10.0, y0=45.0, res=(1e-4, 1e-4), crs="EPSG:4326"),
        "ds": tmp_path / "ds",
    }
    paths["garbage"].write_bytes(b"this is not an image")
    cv2.imwrite(str(paths["png"]), smooth_rgb(32, 32))
    r = invoke("tile", *[a.format(**paths) for a in args])
    assert r.exit_code != 0
    assert needle in r.output
    assert "Traceback" not in r.output
    assert len([ln for ln in r.output.strip().splitlines() if ln.startswith("Error")]) == 1
    assert not (tmp_path / "ds").exists()


def test_cli_refuses_other_arguments_without_overwrite(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(128, 128))
    ds = tmp_path / "ds"
    assert invoke("-q", "tile", src, ds, "--zooms", "0-1", "--tile-size", 64).exit_code == 0
    before = file_stamps(ds)
    r = invoke("-q", "tile", src, ds, "--zooms", "0-2", "--tile-size", 64)
    assert r.exit_code == 1 and "--overwrite" in r.output and "zooms" in r.output
    assert file_stamps(ds) == before
    r = invoke("-q", "tile", src, ds, "--zooms", "0-2", "--tile-size", 64, "--overwrite")
    assert r.exit_code == 0
    assert len(pq.read_table(ds / "tiles.parquet")) == 1 + 4 + 16


def test_an_executor_that_is_none_is_refused_naming_serial(tmp_path):
    """#38: None never means "here" (SERIAL streams here, another Executor cuts stripes there)."""
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(128, 128))
    with open_mosaic(src) as m, pytest.raises(TypeError, match="SERIAL"):
        build_pyramid(m, tmp_path / "ds", TileOptions(zooms=[1], tile_size=T), executor=None)
    assert not (tmp_path / "ds" / "tiles.parquet").exists()
