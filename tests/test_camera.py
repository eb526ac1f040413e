"""The camera convention (DESIGN.md) as properties of footprints, with hand-worked numbers."""

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from gtauav_build.geo.camera import Intrinsics, intrinsics_from_fov, rotation
from gtauav_build.geo.footprint import footprints, project_pixels


def fp(x=0.0, y=0.0, alt=100.0, roll=0.0, pitch=-90.0, yaw=0.0, hfov=60.0, vfov=45.0, w=640, h=480, max_range=1e6):
    fx, fy, cx, cy = intrinsics_from_fov(hfov, vfov, w, h)
    return footprints(np.atleast_1d(x), np.atleast_1d(y), np.atleast_1d(alt), np.atleast_1d(roll),
                      np.atleast_1d(pitch), np.atleast_1d(yaw), Intrinsics(fx, fy, cx, cy, w, h), max_range)


def optical_axis_hit(alt=100.0, roll=0.0, pitch=-90.0, yaw=0.0):
    fx, fy, cx, cy = intrinsics_from_fov(60.0, 45.0, 640, 480)
    g, _ = project_pixels(np.array([[0.0, 0.0, alt]]), rotation([roll], [pitch], [yaw]),
                          np.array([fx]), np.array([fy]), np.array([cx]), np.array([cy]),
                          np.array([[320.0]]), np.array([[240.0]]))
    return g[0, 0]


def test_rotation_is_orthonormal():
    r = rotation([3.0, -7.0], [-85.0, -100.0], [10.0, 250.0])
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)


def test_nadir_footprint_is_w_by_l_rectangle_top_edge_toward_heading():
    f = fp(alt=100.0)
    c = f.corners[0]
    w, ln = 2 * 100 * math.tan(math.radians(30)), 2 * 100 * math.tan(math.radians(22.5))
    # corners TL, TR, BR, BL: image right = east, image top = north at yaw 0
    np.testing.assert_allclose(c, [[-w / 2, ln / 2], [w / 2, ln / 2], [w / 2, -ln / 2], [-w / 2, -ln / 2]], atol=1e-9)
    assert f.location[0] == pytest.approx([0, 0], abs=1e-9)


@pytest.mark.parametrize("yaw", [30.0, 90.0, -135.0])
def test_yaw_turns_the_footprint_clockwise(yaw):
    c = fp(alt=100.0, yaw=yaw).corners[0]
    base = fp(alt=100.0).corners[0]
    a = math.radians(yaw)
    # clockwise rotation by yaw: north -> (sin a, cos a)
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    np.testing.assert_allclose(c, base @ rot.T, atol=1e-9)
    top_mid = (c[0] + c[1]) / 2
    assert top_mid / np.linalg.norm(top_mid) == pytest.approx([math.sin(a), math.cos(a)])


def test_forward_tilt_meets_ground_ahead_and_far_edge_is_longer():
    hit = optical_axis_hit(alt=200.0, pitch=-80.0, yaw=0.0)
    assert hit == pytest.approx([0.0, 200.0 * math.tan(math.radians(10))], abs=1e-9)
    c = fp(alt=200.0, pitch=-80.0).corners[0]
    far, near = np.linalg.norm(c[1] - c[0]), np.linalg.norm(c[2] - c[3])
    assert far > near
    assert c[0, 1] == pytest.approx(c[1, 1]) and c[2, 1] == pytest.approx(c[3, 1])  # a trapezoid
    # far edge: its rays have depth t = h cos(vfov/2) / cos(32.5 deg) along the optical axis
    # (32.5 = 10 tilt + 22.5 half vfov from nadir) and spread t tan(hfov/2) sideways
    t = 200.0 * math.cos(math.radians(22.5)) / math.cos(math.radians(32.5))
    assert far == pytest.approx(2 * t * math.tan(math.radians(30)), rel=1e-9)
    t_near = 200.0 * math.cos(math.radians(22.5)) / math.cos(math.radians(12.5))
    assert near == pytest.approx(2 * t_near * math.tan(math.radians(30)), rel=1e-9)


def test_past_nadir_looks_back():
    hit = optical_axis_hit(alt=100.0, pitch=-100.0, yaw=90.0)
    assert hit == pytest.approx([-100.0 * math.tan(math.radians(10)), 0.0], abs=1e-9)


def test_positive_roll_looks_left_of_heading():
    hit = optical_axis_hit(alt=150.0, roll=8.0, pitch=-90.0, yaw=0.0)
    assert hit == pytest.approx([-150.0 * math.tan(math.radians(8)), 0.0], abs=1e-9)
    hit_e = optical_axis_hit(alt=150.0, roll=8.0, pitch=-90.0, yaw=90.0)  # heading east: left is north
    assert hit_e == pytest.approx([0.0, 150.0 * math.tan(math.radians(8))], abs=1e-9)


@settings(max_examples=50, deadline=None)
@given(alt=st.floats(20, 800), k=st.floats(1.1, 3.0), roll=st.floats(-10, 10), pitch=st.floats(-100, -80),
       yaw=st.floats(-180, 180))
def test_area_grows_with_altitude_squared(alt, k, roll, pitch, yaw):
    a1 = shapely.Polygon(fp(alt=alt, roll=roll, pitch=pitch, yaw=yaw).corners[0]).area
    a2 = shapely.Polygon(fp(alt=alt * k, roll=roll, pitch=pitch, yaw=yaw).corners[0]).area
    assert a2 / a1 == pytest.approx(k * k, rel=1e-9)


@settings(max_examples=50, deadline=None)
@given(alt=st.floats(20, 800), roll=st.floats(-10, 10), pitch=st.floats(-100, -80), yaw=st.floats(-180, 180))
def test_footprint_is_convex(alt, roll, pitch, yaw):
    c = fp(alt=alt, roll=roll, pitch=pitch, yaw=yaw).corners[0]
    poly = shapely.Polygon(c)
    assert poly.is_valid
    assert poly.area == pytest.approx(poly.convex_hull.area, rel=1e-9)


def test_horizon_and_range_are_refused():
    f = fp(pitch=-10.0, vfov=45.0)  # the top edge looks 12.5 degrees above the horizon
    assert not f.ok[0] and "horizon" in f.reason[0]
    assert np.isnan(f.corners[0]).all()
    f = fp(pitch=-30.0, vfov=45.0, max_range=500.0)  # top edge 7.5 deg below: lands ~760 m out
    assert not f.ok[0] and "--max-range 500" in f.reason[0]
    assert fp(pitch=-30.0, vfov=45.0, max_range=5000.0).ok[0]


def test_resolve_intrinsics_hand_worked():
    from gtauav_build.geo.camera import resolve_intrinsics

    # row 0: given for 4000 x 3000, wanted at 400 x 300: a tenth; row 1: only a 90-degree hfov
    fx, fy, cx, cy = resolve_intrinsics([3000.0, np.nan], [3000.0, np.nan], [2000.0, np.nan], [1500.0, np.nan],
                                        [np.nan, 90.0], [np.nan, 2 * math.degrees(math.atan(0.75))],
                                        [4000, 400], [3000, 300], [400, 400], [300, 300])
    np.testing.assert_allclose([fx[0], fy[0], cx[0], cy[0]], [300, 300, 200, 150])
    np.testing.assert_allclose([fx[1], fy[1], cx[1], cy[1]], [200, 200, 200, 150])  # (W / 2) / tan(45 deg)
