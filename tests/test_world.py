"""The second-generation synthetic world (synth/world.py): a pure function of position and seed, with the land
cover and 3D objects it promises, and its files on one grid."""

import numpy as np
import pytest

from gtauav_build.synth.world import ROAD_WIDTH, world_window

from .conftest import invoke

C0, R0 = 200, 3000  # the village's first column and row at 0.5 m


@pytest.fixture(scope="module")
def village():
    """300 x 300 m of seed 1 at 0.5 m: a village by a river, fields and roads (looked at in docs/synthetic.md)."""
    return world_window(C0, R0, 600, 600, 0.5, seed=1)


def test_any_window_holds_the_same_samples_to_the_bit(village):
    rgb, dsm, dem = village
    for col0, row0, w, h in ((C0, R0, 211, 77), (C0 + 211, R0 + 77, 389, 523), (C0 + 40, R0 + 333, 1, 1)):
        part = world_window(col0, row0, w, h, 0.5, seed=1)
        c, r = col0 - C0, row0 - R0
        for whole, piece in zip((rgb, dsm, dem), part):
            assert np.array_equal(whole[r:r + h, c:c + w], piece)
    other = world_window(C0, R0, 600, 600, 0.5, seed=2)[0]
    assert np.mean(other != rgb) > 0.5  # another seed, another world


def test_the_village_has_houses_trees_a_river_and_its_valley(village):
    rgb, dsm, dem = village
    above = dsm - dem
    assert (above >= 0).all()
    water = (np.abs(rgb.astype(int) - (40, 64, 80)).max(-1) < 30) & (above == 0)
    houses = (above > 3.5) & (np.abs(rgb[..., 0].astype(int) - rgb[..., 1]) > 25)  # red and brown roofs
    crowns = (above > 2) & (rgb[..., 1] > rgb[..., 0] + 15)  # green above the ground
    assert water.mean() > 0.01 and houses.mean() > 0.01 and crowns.mean() > 0.01
    # the river runs along the valley's floor: the ground at the water is below the ground away from it
    assert np.median(dem[water]) < np.median(dem[~water]) - 3.0
    # storeys of 3 m on a 1 m plinth, roofs up to a few metres more, trees to 20 m
    assert 4.0 <= above[houses].min() and above.max() < 30.0


def test_roads_are_paved_everywhere_they_run_on_land(village):
    from gtauav_build.synth.world import _field_lattice, _lerp_field, road_angles

    rgb, dsm, dem = village
    us, vs = (C0 + np.arange(600) + 0.5) * 0.5, (R0 + np.arange(600) + 0.5) * 0.5
    i0, j0 = int(us[0] // 4) - 1, int(vs[0] // 4) - 1
    lat = _field_lattice(i0, j0, 80, 80, 1, road_angles(1))
    road = np.array([[_lerp_field(lat, i0, j0, u, v, 2) < ROAD_WIDTH / 2 - 0.5 for u in us[::7]] for v in vs[::7]])
    grey = np.abs(rgb[::7, ::7].astype(int) - rgb[::7, ::7, :1]).max(-1) < 16
    water = np.abs(rgb[::7, ::7].astype(int) - (40, 64, 80)).max(-1) < 30  # no bridges: the river runs over roads
    assert road.mean() > 0.005 and grey[road & ~water].mean() > 0.97


def test_synth_map_world_2_writes_its_dsm_and_dem_on_one_georeferencing(tmp_path):
    import rasterio

    out = [tmp_path / n for n in ("w.tif", "dsm.tif", "dem.tif")]
    r = invoke("-q", "synth", "map", out[0], "--size", 300, "--gsd", 0.5, "--world", 2, "--dsm-out", out[1], "--dem-out",
               out[2], "--seed", 1)
    assert r.exit_code == 0 and r.output.split() == [str(p) for p in out]
    with rasterio.open(out[0]) as a, rasterio.open(out[1]) as b, rasterio.open(out[2]) as c:
        assert a.bounds == b.bounds and a.crs == b.crs == c.crs and a.count == 3
        assert c.res == (2.0, 2.0) and abs(c.bounds.right - a.bounds.right) < 2.0
        assert np.array_equal(a.read(), np.moveaxis(world_window(0, 0, 300, 300, 0.5, seed=1, relief_m=120.0)[0], -1, 0))
        assert (b.read(1) >= c.read(1, out_shape=(300, 300), resampling=rasterio.enums.Resampling.nearest) - 1.0).all()
    refused = invoke("-q", "synth", "map", tmp_path / "x.tif", "--size", 64, "--dsm-out", tmp_path / "d.tif")
    assert refused.exit_code != 0 and "--world 2" in refused.output
    r = invoke("-q", "synth", "map", tmp_path / "winter.tif", "--size", 300, "--gsd", 0.5, "--world", 2, "--seed", 1,
               "--season", "winter")
    assert r.exit_code == 0, r.output
    with rasterio.open(tmp_path / "winter.tif") as a:
        want = world_window(0, 0, 300, 300, 0.5, seed=1, relief_m=120.0, season="winter")[0]
        assert np.array_equal(a.read(), np.moveaxis(want, -1, 0))
    refused = invoke("-q", "synth", "map", tmp_path / "y.tif", "--size", 64, "--season", "snow")
    assert refused.exit_code != 0 and "--world 2" in refused.output


def test_seasons_change_the_land_cover_and_keep_the_surfaces_to_the_bit(village):
    """Another season is the same world: DSM and DEM equal to the bit, the colours its own (leaf-off crowns
    lose their green, harvested fields their crops, snow whitens open ground, the spring's river spreads)."""
    rgb, dsm, dem = village
    crowns = (dsm - dem > 2) & (rgb[..., 1] > rgb[..., 0] + 15)
    water = (np.abs(rgb.astype(int) - (40, 64, 80)).max(-1) < 30) & (dsm == dem)
    seasons = {s: world_window(C0, R0, 600, 600, 0.5, seed=1, season=s) for s in ("autumn", "winter", "snow", "spring")}
    for name, (colour, top, ground) in seasons.items():
        assert np.array_equal(top, dsm) and np.array_equal(ground, dem), name
        assert np.mean(np.abs(colour.astype(int) - rgb).max(-1) > 20) > 0.2, name  # a fifth of the view changes
    winter = seasons["winter"][0].astype(int)
    assert np.mean(winter[crowns][:, 1] > winter[crowns][:, 0] + 15) < 0.2  # few crowns stay green in winter
    snow = seasons["snow"][0].astype(int)
    assert np.mean(snow.min(-1) > 200) > 0.4  # most of the ground lies under snow
    spring = seasons["spring"][0].astype(int)
    spring_water = (np.abs(spring - (40, 64, 80)).max(-1) < 30)
    assert spring_water.sum() > 1.1 * water.sum()  # the flood
    with pytest.raises(KeyError):
        world_window(C0, R0, 4, 4, 0.5, seed=1, season="monsoon")
