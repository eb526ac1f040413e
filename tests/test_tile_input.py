"""`gtauav tile` on rasters as they come: 4-band RGB+NIR, mirrored grids, GCPs only, the whole world, absurd zooms."""

import numpy as np
import pyarrow.parquet as pq
import pytest
import rasterio
from rasterio.control import GroundControlPoint
from rasterio.transform import Affine, from_origin

from .conftest import invoke, smooth_rgb, write_geotiff


def write_bands(path, bands, transform=None, crs="EPSG:32633", photometric=None, gcps=None):
    profile = dict(driver="GTiff", width=bands[0].shape[1], height=bands[0].shape[0], count=len(bands), dtype="uint8")
    if transform is not None:
        profile["transform"] = transform
    if crs and gcps is None:
        profile["crs"] = crs
    if photometric:
        profile["photometric"] = photometric
    with rasterio.open(path, "w", **profile) as dst:
        for i, b in enumerate(bands, 1):
            dst.write(b, i)
        if gcps is not None:
            dst.gcps = (gcps, rasterio.crs.CRS.from_string(crs))
    return path


def test_rgb_plus_nir_keeps_rgb_and_says_band_4_was_dropped(tmp_path):
    rgb = smooth_rgb(256, 256)
    nir = np.zeros((256, 256), np.uint8)  # read as alpha it would blank every tile
    src = write_bands(tmp_path / "rgbn.tif", [rgb[..., 0], rgb[..., 1], rgb[..., 2], nir],
                      transform=from_origin(1000, 5000, 1, 1), photometric="RGB")
    with rasterio.open(src) as ds:
        assert ds.colorinterp[3].name != "alpha"  # what GDAL reports for an unmarked fourth band
    r = invoke("tile", src, tmp_path / "ds", "--zooms", "0", "--tile-size", "256")
    assert r.exit_code == 0, r.output
    assert "dropped band(s) [4]" in r.output
    t = pq.read_table(tmp_path / "ds" / "tiles.parquet").to_pylist()
    assert len(t) == 1 and t[0]["valid_fraction"] == 1.0
    import cv2

    tile = cv2.imread(str(tmp_path / "ds" / t[0]["path"]))[..., ::-1]
    assert np.abs(tile.astype(int) - rgb.astype(int)).max() <= 1


def test_warping_rgb_plus_nir_follows_the_same_alpha_rule(tmp_path):
    """#27's trap: the warp took an unmarked fourth band for alpha while plain tiling did not. One rule now:
    band 4 is dropped as colour, and the warp adds its own alpha for the pixels outside the warped map."""
    from gtauav_build.tiles.source import open_warped_mosaic

    rgb = smooth_rgb(64, 64)
    src = write_bands(tmp_path / "rgbn-lonlat.tif", [rgb[..., 0], rgb[..., 1], rgb[..., 2], np.zeros((64, 64), np.uint8)],
                      transform=from_origin(17.5, 45.01, 0.0002, 0.0002), crs="EPSG:4326", photometric="RGB")
    with open_warped_mosaic(src) as m:
        assert m.color_bands == [1, 2, 3] and m.alpha_band == 5  # the warp's own alpha, after the four bands
        _, valid = m.read(0, m.height, 0, m.width)
        assert valid is not None and 0.5 < valid.mean() < 1  # 2.5 degrees east of zone 33N's meridian: turned


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")  # the GCP file, before its GCPs
def test_mirrored_and_gcp_only_rasters_are_refused_in_one_line(tmp_path):
    rgb = smooth_rgb(64, 64)
    bands = [rgb[..., i] for i in range(3)]
    east_west = write_bands(tmp_path / "ew.tif", bands, transform=Affine(-1.0, 0, 1064, 0, -1.0, 5000))
    r = invoke("tile", east_west, tmp_path / "a", "--zooms", "0", "--tile-size", "64")
    assert r.exit_code == 1 and "mirrored east-west (pixel width -1" in r.output and "Traceback" not in r.output
    south_up = write_bands(tmp_path / "su.tif", bands, transform=Affine(1.0, 0, 1000, 0, 1.0, 4936))
    r = invoke("tile", south_up, tmp_path / "b", "--zooms", "0", "--tile-size", "64")
    assert r.exit_code == 1 and "south-up" in r.output
    gcps = [GroundControlPoint(row=r_, col=c_, x=500000 + c_, y=4500000 - r_) for r_, c_ in ((0, 0), (0, 63), (63, 0))]
    only_gcps = write_bands(tmp_path / "gcp.tif", bands, gcps=gcps)
    for extra in ([], ["--warp"]):
        r = invoke("tile", only_gcps, tmp_path / "c", "--zooms", "0", "--tile-size", "64", *extra)
        assert r.exit_code == 1 and "3 ground control points" in r.output and "-t_srs EPSG:32633" in r.output, r.output


def test_warp_refuses_the_whole_world_and_a_crs_that_disagrees(tmp_path):
    rgb = smooth_rgb(90, 180)
    world = write_bands(tmp_path / "world.tif", [rgb[..., i] for i in range(3)],
                        transform=from_origin(-180, 90, 2, 2), crs="EPSG:4326")
    r = invoke("tile", world, tmp_path / "w", "--zooms", "0", "--tile-size", "64", "--warp")
    assert r.exit_code == 1 and "spans 360.0 x 180.0 degrees" in r.output and "Traceback" not in r.output
    projected = write_geotiff(tmp_path / "utm.tif", smooth_rgb(64, 64))  # EPSG:32633
    r = invoke("tile", projected, tmp_path / "p", "--zooms", "0", "--tile-size", "64", "--warp", "--crs", "EPSG:32634")
    assert r.exit_code == 1 and "does not match --crs" in r.output
    r = invoke("-q", "tile", projected, tmp_path / "p", "--zooms", "0", "--tile-size", "64", "--warp", "--crs", "EPSG:32633")
    assert r.exit_code == 0, r.output


def test_zooms_far_past_the_mosaic_need_force(tmp_path):
    src = write_geotiff(tmp_path / "small.tif", smooth_rgb(212, 180))
    r = invoke("tile", src, tmp_path / "ds", "--zooms", "12")
    # 212 px on 256 px tiles is level log2(212/256) = -0.27; level 12 is 2^12.27 = 4946x finer
    assert r.exit_code == 2 and "4,946x the resolution of the 212 px mosaic" in r.output
    assert "sensible for this mosaic: 0-3" in r.output and "--force" in r.output
    assert not (tmp_path / "ds").exists()
    r = invoke("tile", src, tmp_path / "ds", "--zooms", "24")
    assert r.exit_code == 2 and "--force" in r.output
    tiny = write_geotiff(tmp_path / "tiny.tif", smooth_rgb(20, 20))  # level 0.32 on 16 px tiles: 4 is the deepest
    r = invoke("tile", tiny, tmp_path / "t", "--zooms", "5", "--tile-size", "16")
    assert r.exit_code == 2 and "sensible for this mosaic: 0-4" in r.output
    r = invoke("-q", "tile", tiny, tmp_path / "t", "--zooms", "5", "--tile-size", "16", "--force")
    assert r.exit_code == 0, r.output
    assert pq.read_table(tmp_path / "t" / "tiles.parquet").num_rows == 32 * 32
