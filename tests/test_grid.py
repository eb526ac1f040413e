"""Tile grid arithmetic: bounds from an independent formula, point <-> tile roundtrips."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gtauav_build.tiles.grid import TileGrid, parse_tile_name, tile_name

GRID = TileGrid(origin_x=-1234.5, origin_y=987.25, width_m=11059.2, height_m=8000.0, tile_size=256)


def test_gsd_halves_per_level():
    for z in range(0, 8):
        assert math.isclose(GRID.gsd(z), 11059.2 / (256 * 2**z))
        assert math.isclose(GRID.gsd(z) / GRID.gsd(z + 1), 2.0)


def test_bounds_hand_worked():
    # zoom 2: tile span 11059.2 / 4 = 2764.8 m; offset 128 px at gsd 10.8 m = 1382.4 m
    b = GRID.tile_bounds(2, 128, 1, 0)
    assert math.isclose(b.minx, -1234.5 + 2764.8 + 1382.4)
    assert math.isclose(b.maxx, b.minx + 2764.8)
    assert math.isclose(b.maxy, 987.25 - 1382.4)
    assert math.isclose(b.miny, b.maxy - 2764.8)


def test_mosaic_bounds_hand_worked():
    # north-west origin (-1234.5, 987.25), 11059.2 m east, 8000 m south
    assert all(math.isclose(a, b) for a, b in zip(GRID.bounds, (-1234.5, -7012.75, 9824.7, 987.25)))


def test_tile_counts_cover_mosaic():
    # longer side: exactly 2^z tiles at offset 0; shorter side 8000 / 2764.8 -> 3 tiles at z2
    assert GRID.tile_counts(2, 0) == (4, 3)
    # an offset grid starts half a tile in, so it needs ceil((W_px - 128) / 256) tiles
    assert GRID.tile_counts(2, 128) == (4, 3)
    assert GRID.tile_counts(0, 0) == (1, 1)


@settings(max_examples=300, deadline=None)
@given(z=st.integers(0, 9), o=st.sampled_from([0, 64, 128, 255]), x=st.integers(0, 600), y=st.integers(0, 600))
def test_own_corner_maps_back(z, o, x, y):
    b = GRID.tile_bounds(z, o, x, y)
    # the tile owns its west and north edges ...
    assert GRID.tile_for_point(z, o, b.minx, b.maxy) == (x, y)
    assert GRID.tile_for_point(z, o, *b.center) == (x, y)
    # ... and not its east and south edges: those belong to the neighbours
    assert GRID.tile_for_point(z, o, b.maxx, b.maxy) == (x + 1, y)
    assert GRID.tile_for_point(z, o, b.minx, b.miny) == (x, y + 1)


@settings(max_examples=300, deadline=None)
@given(z=st.integers(0, 8), o=st.sampled_from([0, 100]),
       px=st.floats(-1234.5, 9824.7), py=st.floats(-7012.75, 987.25))
def test_point_lies_in_its_tile(z, o, px, py):
    x, y = GRID.tile_for_point(z, o, px, py)
    b = GRID.tile_bounds(z, o, x, y)
    assert b.minx <= px < b.maxx
    assert b.miny < py <= b.maxy


def test_name_roundtrip():
    assert tile_name(5, 128, 3, 17, "png") == "5_128_3_17.png"
    assert parse_tile_name("satellite/5_128_3_17.png") == (5, 128, 3, 17)
    for bad in ["5_1_2.png", "a_b_c_d.png", "5_1_2_3_4.png"]:
        try:
            parse_tile_name(bad)
        except ValueError as exc:
            assert bad in str(exc)
        else:
            raise AssertionError(f"{bad} parsed")


def test_one_parser_for_both_gta_namings():
    from gtauav_build.tiles.grid import tile_name_scheme

    assert parse_tile_name("6_21_40.png", allow_short=True) == (6, 0, 21, 40)  # GTA-UAV's older naming
    assert parse_tile_name("maps/03/satellite/5_128_3_17.jpg", allow_short=True) == (5, 128, 3, 17)
    with pytest.raises(ValueError, match="5_1_2_3_4.png"):
        parse_tile_name("5_1_2_3_4.png", allow_short=True)
    assert [tile_name_scheme(n) for n in ("5_0_3_7.png", "6_21_40.JPG", "5_0_3_7.txt", "a_b_c.png", "5_3.png")] == \
        ["zoom_offset_x_y", "zoom_x_y", None, None, None]
