"""Footprints on terrain against independent references: a closed form on a tilted plane, brute-force dense
sampling along each ray on sinusoidal hills, the geometry of a cliff; DEM files in another CRS; altitude datums."""

import numpy as np
import pytest

from gtauav_build.geo import terrain as terrain_module
from gtauav_build.geo.camera import Intrinsics, intrinsics_from_fov
from gtauav_build.geo.footprint import footprints, outline_pixels, terrain_footprints
from gtauav_build.geo.ray_status import HIT, LOST, UP
from gtauav_build.geo.terrain import FlatTerrain, FunctionTerrain, GridTerrain, camera_heights, cast_rays, open_dem
from gtauav_build.pairing.iou import polygon_area, quad_box_iou

from .conftest import write_geotiff


def _rays(n, seed):
    """Oblique and steep downward rays from cameras 80-400 m up."""
    rng = np.random.default_rng(seed)
    o = np.stack([rng.uniform(-200, 200, n), rng.uniform(-200, 200, n), rng.uniform(80, 400, n)], -1)
    az = rng.uniform(0, 2 * np.pi, n)
    down = rng.uniform(np.radians(25), np.radians(90), n)  # below the horizon
    d = np.stack([np.cos(down) * np.cos(az), np.cos(down) * np.sin(az), -np.sin(down)], -1)
    return o, d


def test_tilted_plane_matches_the_closed_form():
    a, b, c = 0.2, -0.15, 30.0
    o, d = _rays(400, 0)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    t = (c + a * o[:, 0] + b * o[:, 1] - o[:, 2]) / (d[:, 2] - a * d[:, 0] - b * d[:, 1])
    want = o[:, :2] + t[:, None] * d[:, :2]
    plane = FunctionTerrain(lambda x, y: a * x + b * y + c, res=2.0)
    hits = cast_rays(o, d, plane, max_range=1e5)
    assert hits.ok.all()
    assert np.abs(hits.xy - want).max() < 0.01  # the target is 0.1 m
    # the same plane as a DEM grid: bilinear interpolation of a plane is the plane
    xs = np.arange(-3000, 3000, 5.0) + 2.5
    ys = np.arange(3000, -3000, -5.0) - 2.5
    grid = GridTerrain(a * xs[None, :] + b * ys[:, None] + c, -3000.0, 3000.0, 5.0, 5.0, res=5.0)
    hits = cast_rays(o, d, grid, max_range=1e5)
    assert hits.ok.all() and np.abs(hits.xy - want).max() < 0.01


def _brute_force(o, d, f, t_end=5000.0, n=400_001):
    """First crossing of z = f(x, y) found by sampling every ray densely, then bisecting the sign change."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    out = np.full((len(o), 2), np.nan)
    ts = np.linspace(0.0, t_end, n)
    for i in range(len(o)):
        p = o[i] + ts[:, None] * d[i]
        below = np.flatnonzero(p[:, 2] - f(p[:, 0], p[:, 1]) <= 0)
        if not len(below):
            continue
        lo, hi = ts[below[0] - 1], ts[below[0]]
        for _ in range(60):
            mid = (lo + hi) / 2
            q = o[i] + mid * d[i]
            lo, hi = (lo, mid) if q[2] - f(q[0], q[1]) <= 0 else (mid, hi)
        out[i] = (o[i] + hi * d[i])[:2]
    return out


def test_sinusoidal_hills_match_dense_sampling():
    def hills(x, y):
        return 40 * np.sin(x / 90.0) * np.cos(y / 70.0) + 15 * np.sin((x + y) / 35.0)

    o, d = _rays(60, 1)
    o[:, 2] += 60  # above the highest hill
    want = _brute_force(o, d, hills)
    hits = cast_rays(o, d, FunctionTerrain(hills, res=2.0), max_range=1e5)
    assert hits.ok.all() and not np.isnan(want).any()
    assert np.abs(hits.xy - want).max() < 0.1


def ridge_grid() -> GridTerrain:
    """Gentle ground with one narrow, steep ridge (slope 3 beside 0.02): the local slope bound varies 200-fold."""
    xs = np.arange(-300.0, 300.0, 2.0) + 1.0
    x, y = np.meshgrid(xs, xs[::-1])
    z = 0.02 * x + 12.0 * np.clip(1 - np.abs(x - 40.0) / 2.0, 0, None) * (np.abs(y) < 150)
    return GridTerrain(z, -300.0, 300.0, 2.0, 2.0, res=2.0)


def test_the_local_slope_bound_holds_within_its_reach():
    """Independent of the marcher: for random pairs of points no farther apart than the reach, the height
    changes by no more than the bound at the first point times their distance."""
    grid = ridge_grid()
    rng = np.random.default_rng(3)
    p = rng.uniform(-290, 290, (20000, 2))
    s, reach = grid.slope_near(p[:, 0], p[:, 1])
    ang, r = rng.uniform(0, 2 * np.pi, len(p)), reach * np.sqrt(rng.uniform(0, 1, len(p)))
    q = np.clip(p + np.stack([np.cos(ang), np.sin(ang)], -1) * r[:, None], -299, 299)
    dh = np.abs(grid.height(q[:, 0], q[:, 1]) - grid.height(p[:, 0], p[:, 1]))
    dist = np.hypot(*(q - p).T)
    assert (dh <= s * dist + 1e-9).all()
    assert s.min() < 0.05 and s.max() > 2  # local: gentle far from the ridge, steep beside it


def test_rays_over_a_steep_ridge_on_a_dem_match_dense_sampling():
    grid = ridge_grid()
    o, d = _rays(80, 4)
    o[:, 2] += 20
    d[:, :2] *= 3  # grazing rays, which cross the ridge or graze it
    want = _brute_force(o, d, grid.height, t_end=3000.0)
    hits = cast_rays(o, d, grid, max_range=1e5)
    ok = ~np.isnan(want).any(1)
    assert ok.sum() >= 20 and (hits.ok == ok).all()  # the others leave the DEM (28 of 80 meet it)
    assert np.abs(hits.xy[ok] - want[ok]).max() < 0.1


def test_the_exact_cast_and_the_numpy_march_end_rays_alike(monkeypatch):
    """geo/heightfield.py's exact cast against terrain._march (sphere tracing to 0.1 mm) on the ridge: rays from
    off the grid, below it, pointing up, leaving it, going out of range end the same way, and meet the ground at
    the same points (rays steeper than 20 degrees: a grazing ray is met within the march's tolerance of it)."""
    grid = ridge_grid()
    rng = np.random.default_rng(5)
    n = 4000
    o = np.stack([rng.uniform(-320, 320, n), rng.uniform(-320, 320, n), rng.uniform(-10, 300, n)], -1)
    az, down = rng.uniform(0, 2 * np.pi, n), rng.uniform(np.radians(-5), np.radians(90), n)
    down[down > 0] = np.maximum(down[down > 0], np.radians(20))
    d = np.stack([np.cos(down) * np.cos(az), np.cos(down) * np.sin(az), -np.sin(down)], -1)
    exact = cast_rays(o, d, grid, max_range=400.0)
    grid._all_finite = False  # as if it had a hole: where a ray comes down to the grid's top, heights interpolated
    assert np.array_equal(cast_rays(o, d, grid, max_range=400.0).status, exact.status)
    monkeypatch.setattr(terrain_module, "_compiled_grid", lambda t: False)
    plain = cast_rays(o, d, grid, max_range=400.0)
    assert exact.reason.tolist() == plain.reason.tolist()
    assert np.abs(exact.xy - plain.xy)[exact.ok].max() < 1e-3
    assert len(set(plain.reason.tolist())) == 6 and exact.ok.sum() > 1000  # every end but grazing, many hits


def test_rays_that_come_down_to_the_grids_top_at_its_edge_end_as_numpys(monkeypatch):
    """A ray that comes down to the grid's highest point off the grid is off it (LOST) before it could meet it;
    on a grid of finite heights the kernel checks that point's bounds instead of interpolating there: rays
    crossing the top within a metre either side of the east edge end as with interpolation, and as numpy's."""
    grid = GridTerrain(np.full((20, 30), 10.0), 0.0, 40.0, 2.0, 2.0, res=2.0)  # flat: met where it is at the top
    reach = 20.0 + np.linspace(-1.0, 1.0, 401)  # metres east of the camera where each ray is at the top; the
    # middle one meets the ground on the edge itself, which is ground (the coverage is closed)
    o = np.tile([40.0, 20.0, 50.0], (len(reach), 1))
    d = np.stack([reach, np.zeros_like(reach), np.full_like(reach, -40.0)], -1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    bounds = cast_rays(o, d, grid, max_range=1e4)
    grid._all_finite = False
    interpolated = cast_rays(o, d, grid, max_range=1e4)
    monkeypatch.setattr(terrain_module, "_compiled_grid", lambda t: False)
    plain = cast_rays(o, d, grid, max_range=1e4)
    assert np.array_equal(bounds.status, interpolated.status) and bounds.reason.tolist() == plain.reason.tolist()
    assert (bounds.status[:201] == HIT).all() and (bounds.status[201:] == LOST).all()  # the edge at x = 60
    assert bounds.xy[200, 0] == plain.xy[200, 0] == 60.0


def city_grid() -> GridTerrain:
    """Hills with 400 boxes of 4-30 m on them (walls one 0.5 m cell wide) and a gabled roof's slopes."""
    rng = np.random.default_rng(8)
    xs = np.arange(-150.0, 150.0, 0.5) + 0.25
    x, y = np.meshgrid(xs, xs[::-1])
    z = 20 * np.sin(x / 70.0) * np.cos(y / 55.0)
    for _ in range(400):
        cx, cy, w, h, tall = rng.uniform(-140, 140), rng.uniform(-140, 140), *rng.uniform(3, 14, 2), rng.uniform(4, 30)
        box = (np.abs(x - cx) < w / 2) & (np.abs(y - cy) < h / 2)
        z = np.where(box, np.maximum(z, z.min() + tall + 0.3 * (h / 2 - np.abs(y - cy))), z)
    return GridTerrain(z, -150.0, 150.0, 0.5, 0.5, res=0.5)


def test_rays_among_the_walls_of_a_town_match_dense_sampling():
    """The exact cast on a DSM of cliffs against sampling each ray every 2.5 mm: the first point below the ground,
    bisected (a ray that cuts a corner by less than that is the sampling's miss, not the cast's)."""
    grid = city_grid()
    rng = np.random.default_rng(9)
    n = 150
    o = np.stack([rng.uniform(-70, 70, n), rng.uniform(-70, 70, n), rng.uniform(60, 120, n)], -1)
    az, down = rng.uniform(0, 2 * np.pi, n), rng.uniform(np.radians(45), np.radians(90), n)  # stays on the grid
    d = np.stack([np.cos(down) * np.cos(az), np.cos(down) * np.sin(az), -np.sin(down)], -1)
    hits = cast_rays(o, d, grid, max_range=1e4)
    want = _brute_force(o, d, grid.height, t_end=400.0, n=160_001)
    ok = np.isfinite(want).all(1)  # the others leave the grid before they meet it
    assert (hits.ok == ok).all() and ok.sum() >= 140
    err = np.hypot(*(hits.xy[ok] - want[ok]).T)
    assert np.mean(err < 0.01) >= 0.98 and np.median(err) < 1e-3
    on_boxes = hits.z[ok] > 20 * np.sin(hits.xy[ok, 0] / 70.0) * np.cos(hits.xy[ok, 1] / 55.0) + 2.0
    assert on_boxes.sum() >= 20  # roofs and walls, not only the hills


def test_compiled_heights_are_numpys_bilinear_heights(monkeypatch):
    rng = np.random.default_rng(6)
    grids = []
    for rows, cols in ((2, 2), (2, 7), (9, 2), (40, 30)):
        z = rng.normal(0, 20, (rows, cols))
        z[rng.uniform(size=z.shape) < 0.1] = np.nan
        grids.append(GridTerrain(z, 3.0, 50.0, 1.5, 2.5))
    # inside, on the edges and outside: 1 m around each grid
    pts = [(rng.uniform(2.0, 4.0 + 1.5 * g.z.shape[1], 3000), rng.uniform(49.0 - 2.5 * g.z.shape[0], 51.0, 3000))
           for g in grids]
    s = np.array([0.3, -0.6, 0.742])
    s /= np.linalg.norm(s)
    compiled = [g.height(x, y) for g, (x, y) in zip(grids, pts)]
    # surface_facing's compiled kernel skips the bounds of points well inside the grid: near its edges, at holes
    # and off it, its differences must still be numpy's (NaN where a neighbour is off the grid or unknown)
    facing = [terrain_module.surface_facing(g, x, y, s) for g, (x, y) in zip(grids, pts)]
    monkeypatch.setattr(terrain_module, "_compiled_grid", lambda t: False)
    for g, (x, y), got, cos in zip(grids, pts, compiled, facing):
        want = g.height(x, y)
        assert np.array_equal(got, want, equal_nan=True) and 0 < np.isfinite(want).sum() < len(x)
        assert np.array_equal(cos, terrain_module.surface_facing(g, x, y, s))
        assert (cos == s[2]).sum() > 100 and (cos != s[2]).sum() > 100  # flat where a neighbour is unknown


def test_a_views_rays_made_in_the_kernel_are_numpys_pixel_rays(monkeypatch):
    """cast_view on a grid makes each pixel's ray inside the compiled march; the numpy path (pixel_rays turned by
    the rotation, then cast_rays' march) meets the town at the same points and ends the same rays, and the
    compiled surface_facing equals the numpy central differences."""
    from gtauav_build.geo.camera import rotation
    from gtauav_build.geo.terrain import cast_view, surface_facing

    grid = city_grid()
    rot = rotation([3.0], [-80.0], [37.0])[0]
    intr = tuple(float(v) for v in intrinsics_from_fov(60.0, 45.0, 96, 64))
    compiled = cast_view(rot, (10.0, -20.0, 100.0), intr, 96, 64, grid, 1e4)
    s = np.array([0.4, -0.5, 0.768])
    s /= np.linalg.norm(s)
    ok = compiled.ok
    cos = surface_facing(grid, compiled.xy[ok, 0], compiled.xy[ok, 1], s)
    monkeypatch.setattr(terrain_module, "_compiled_grid", lambda t: False)
    plain = cast_view(rot, (10.0, -20.0, 100.0), intr, 96, 64, grid, 1e4)
    assert compiled.reason.tolist() == plain.reason.tolist() and ok.all()
    assert np.abs(compiled.xy - plain.xy).max() < 1e-3  # the numpy march stops within its 0.1 mm tolerance
    x, y, e = compiled.xy[ok, 0], compiled.xy[ok, 1], 0.25
    gx = np.nan_to_num((grid.height(x + e, y) - grid.height(x - e, y)) / (2 * e))
    gy = np.nan_to_num((grid.height(x, y + e) - grid.height(x, y - e)) / (2 * e))
    assert np.array_equal(cos, (s[2] - gx * s[0] - gy * s[1]) / np.sqrt(1 + gx * gx + gy * gy))
    assert (cos < 0.5).any() and (cos > 0.9).any()  # walls and roofs as well as open ground


def test_a_views_blocks_start_from_their_bound_and_meet_the_same_points_to_the_bit():
    """Each block of pixels' rays starts its walk from the block's bound (march_grid._block_floor): the same
    points and endings, to the bit, as every ray walked from the grid's top, on the town, over a hole of no data,
    from a camera looking past the horizon and from one beside the grid."""
    from gtauav_build.geo.camera import rotation
    from gtauav_build.geo.march_grid import view_points

    town = city_grid()
    holed = city_grid()
    holed.z[200:260, 300:330] = np.nan
    intr = tuple(float(v) for v in intrinsics_from_fov(70.0, 52.0, 90, 61))  # blocks cut short at both edges
    started_low, seen = 0, set()
    for grid, origin, roll, pitch, yaw in [(town, (10.0, -20.0, 100.0), 3.0, -80.0, 37.0),
                                           (town, (-60.0, 40.0, 45.0), 0.0, -25.0, 200.0),  # past the horizon
                                           (town, (0.0, 0.0, 160.0), -5.0, -90.0, 0.0),
                                           (holed, (20.0, 30.0, 90.0), 0.0, -70.0, 120.0),
                                           (town, (-165.0, 10.0, 80.0), 0.0, -60.0, 90.0)]:  # beside the grid
        rot = rotation([roll], [pitch], [yaw])[0]
        fast = view_points(grid, rot, origin, intr, 90, 61, 1e4)
        plain = view_points(grid, rot, origin, intr, 90, 61, 1e4, bounds=False)
        assert np.array_equal(fast[0], plain[0], equal_nan=True) and np.array_equal(fast[1], plain[1])
        started_low += (fast[1] == HIT).sum()
        seen |= set(fast[1].tolist())
    assert started_low > 20_000 and {LOST, UP} <= seen  # most rays met the ground
    # the bound itself: no ray of a block meets the ground above its floor
    from gtauav_build.geo.march_grid import _block_floor, _grid_args

    z, x0, y0, cx, cy, pyr, offsets, lrows, lcols = _grid_args(town)
    rot = np.ascontiguousarray(rotation([3.0], [-80.0], [37.0])[0])
    xyz, status = view_points(town, rot, (10.0, -20.0, 100.0), intr, 90, 61, 1e4)
    xyz = xyz.reshape(61, 90, 3)
    floors = []
    for v0 in range(0, 61, 8):
        for u0 in range(0, 90, 8):
            f = _block_floor(rot, np.array([10.0, -20.0, 100.0]), np.array(intr), u0, v0, min(u0 + 8, 90) - 1,
                             min(v0 + 8, 61) - 1, float(town.top()), x0, y0, cx, cy, pyr, offsets, lrows, lcols,
                             *z.shape)
            assert np.isnan(f) or (xyz[v0:v0 + 8, u0:u0 + 8, 2] <= f).all()
            floors.append(f)
    assert np.isfinite(floors).mean() > 0.9 and np.nanmedian(floors) < town.top() - 5


def test_the_walks_step_to_the_next_square_is_the_squares_own_rule():
    """heightfield._next_square steps one square along the axis a ray crosses; wherever it does, it must give
    what _square computes from t, on rays of every slope (nearly along an axis, across corners) and far out on the
    grid."""
    from gtauav_build.geo.heightfield import _next_square, _node_exit, _square, domain_exit

    rng = np.random.default_rng(12)
    rows = cols = 3000
    stepped = 0
    for i in range(30_000):
        ang = rng.choice([rng.uniform(0, 2 * np.pi), rng.choice([0, 0.5, 1, 1.5]) * np.pi + rng.normal(0, 1e-7)])
        dc, dr = np.cos(ang) * 2.0, np.sin(ang) * 2.0
        if i % 3 == 0:  # anywhere
            c0, r0 = rng.uniform(-0.5, cols - 0.5, 2)
            t = rng.uniform(0, min(500.0, domain_exit(rows, cols, c0, r0, dc, dr)))  # the walk stays on the grid
        else:  # through a corner (n, m) at T, or past a column boundary a hair ahead
            n, m, big_t = rng.integers(200, 2800), rng.integers(200, 2800), rng.uniform(1, 400)
            c0, r0 = n - big_t * dc, m - big_t * dr
            if i % 3 == 2:
                c0 += rng.normal(0, 1e-12) * (1 + big_t)
            t = big_t * (1 - rng.uniform(0, 1e-6))
            if not (-0.5 < c0 < cols - 0.5 and -0.5 < r0 < rows - 0.5):
                continue
        kc, kr = _square(c0, dc, t, cols), _square(r0, dr, t, rows)
        ec = _node_exit(kc, 0, c0, 1.0 / dc if dc != 0 else 0.0)
        er = _node_exit(kr, 0, r0, 1.0 / dr if dr != 0 else 0.0)
        t_out = min(ec, er)
        slack_c, slack_r = 1e-12 * (1 + 2 * abs(c0) + 2 * cols), 1e-12 * (1 + 2 * abs(r0) + 2 * rows)
        got = _next_square(kc, kr, c0, r0, dc, dr, t_out, ec, er, 0, rows, cols, slack_c, slack_r)
        assert got == (_square(c0, dc, t_out, cols), _square(r0, dr, t_out, rows)), (c0, r0, dc, dr, t)
        stepped += got != (kc, kr) and abs(er - ec) > 1e-6
    assert stepped > 5_000


def _shadowed_by_sampling(p, s, f, top, lift=0.1, step=0.01):
    """Independent of the marcher: sample each ray toward the sun every centimetre until it is above ``top``."""
    out = np.zeros(len(p), bool)
    for i, q in enumerate(p + [0, 0, lift]):
        ts = np.arange(0.0, max((top - q[2]) / s[2], 0.0) + step, step)
        r = q + ts[:, None] * s
        out[i] = (r[:, 2] - f(r[:, 0], r[:, 1]) <= 1e-4).any()
    return out


def test_shadows_behind_a_ridge_match_dense_sampling(monkeypatch):
    grid = ridge_grid()
    rng = np.random.default_rng(7)
    xy = np.stack([rng.uniform(-100, 100, 300), rng.uniform(-140, 140, 300)], -1)
    p = np.concatenate([xy, grid.height(xy[:, 0], xy[:, 1])[:, None]], 1)
    s = np.array([np.cos(np.radians(15)), 0.1, np.sin(np.radians(15))])  # low, from the east, a little north
    s /= np.linalg.norm(s)
    want = _shadowed_by_sampling(p, s, grid.height, grid.top())
    compiled = terrain_module.shadowed(p, s, grid)
    monkeypatch.setattr(terrain_module, "_compiled_grid", lambda t: False)
    plain = terrain_module.shadowed(p, s, grid)
    assert 30 < want.sum() < 270  # west of the ridge, within ~45 m of it: shadow
    assert (compiled == want).all() and (plain == want).all()


def test_shadows_among_the_walls_of_a_town_match_dense_sampling():
    """Shadow rays climb out of the node they start in as soon as they are above its parent's highest point
    (heightfield.first_hit): on the town's walls and roofs, against sampling every centimetre."""
    grid = city_grid()
    rng = np.random.default_rng(12)
    xy = np.stack([rng.uniform(-60, 60, 200), rng.uniform(-60, 60, 200)], -1)
    p = np.concatenate([xy, grid.height(xy[:, 0], xy[:, 1])[:, None]], 1)
    s = np.array([np.cos(np.radians(35)) * 0.6, np.cos(np.radians(35)) * -0.8, np.sin(np.radians(35))])
    want = _shadowed_by_sampling(p, s, grid.height, grid.top())
    got = terrain_module.shadowed(p, s, grid)
    assert 40 < want.sum() < 160  # behind the boxes and the hills
    assert (got == want).mean() >= 0.99  # a ray grazing a corner by less than a centimetre may differ


def test_a_wall_casts_the_shadow_its_height_and_the_suns_elevation_give():
    """By hand: a 50 m wall at x = 0 and the sun in the east at 45 degrees shade the ground west of it up to 50 m
    away (less the ray's 0.1 m lift); on the grid the wall is a bilinear ramp one 1 m cell wide."""
    xs = np.arange(-100.0, 20.0, 1.0) + 0.5
    z = np.where(xs[None, :] > 0, 50.0, 0.0) * np.ones((40, 1))
    grid = GridTerrain(z, -100.0, 20.0, 1.0, 1.0)
    x = np.arange(-60.0, -2.0, 0.25)
    p = np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1)
    s = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)
    dark = terrain_module.shadowed(p, s, grid)
    assert dark[x > -48.5].all() and not dark[x < -50.5].any()
    wall = FunctionTerrain(lambda x, y: np.where(x >= 0, 50.0, 0.0), res=0.5)  # a true wall, the 45-degree march
    dark = terrain_module.shadowed(p, s, wall)
    assert dark[x > -49.8].all() and not dark[x < -50.0].any()


def test_a_cliff_is_met_on_its_face_or_its_top():
    h = 50.0

    def cliff(x, y):
        return np.where(x >= 0, h, 0.0)

    o = np.array([[-100.0, 0, 60], [-100.0, 0, 120], [-100.0, 0, 200]])
    d = np.array([[1.0, 0, -0.2], [1.0, 0, -0.2], [1.0, 0, -1.0]])
    hits = cast_rays(o, d, FunctionTerrain(cliff, res=0.5), max_range=1e4)
    assert hits.ok.all()
    # 1: at x = 0 the ray is 40 m up, below the top: it meets the face, at x = 0
    assert abs(hits.xy[0, 0]) < 0.01 and abs(hits.z[0] - 40.0) < 0.01
    # 2: 100 m up at the face, it passes over and lands on the top where z = 50: x = (120 - 50) / 0.2 - 100
    assert abs(hits.xy[1, 0] - 250.0) < 0.01
    # 3: steep, it is 100 m up at the face and lands on the top where 200 - (x + 100) = 50: x = 50
    assert abs(hits.xy[2, 0] - 50.0) < 0.01 and abs(hits.z[2] - h) < 0.01
    o2 = np.array([[-100.0, 0, 60]])  # the same slope from lower down lands on the low side: x = -40
    low = cast_rays(o2, np.array([[1.0, 0, -1.0]]), FunctionTerrain(cliff, res=0.5), max_range=1e4)
    assert abs(low.xy[0, 0] + 40.0) < 0.01 and abs(low.z[0]) < 0.01


def test_rays_that_miss_go_out_of_range_or_off_the_dem_say_so():
    grid = GridTerrain(np.zeros((10, 10)), 0.0, 100.0, 10.0, 10.0, res=10.0)
    o = np.array([[50.0, 50, 100], [50.0, 50, 100], [50.0, 50, 100], [500.0, 50, 100], [50.0, 50, -5]])
    d = np.array([[0.0, 0, -1], [1.0, 0, 0.1], [1.0, 0, -0.05], [0.0, 0, -1], [0.0, 0, -1]])
    hits = cast_rays(o, d, grid, max_range=1e5)
    assert hits.ok.tolist() == [True, False, False, False, False]
    assert "above the horizon" in hits.reason[1]
    assert "leaves the DEM" in hits.reason[2]
    assert "no height at the camera's position" in hits.reason[3]
    assert "at or below the ground" in hits.reason[4]
    far = cast_rays(o[:1] + [0, 0, 0], np.array([[1.0, 0, -0.01]]), FlatTerrain(0.0), max_range=500)
    assert "farther than --max-range" in far.reason[0]


def test_bilinear_grid_by_hand():
    g = GridTerrain(np.array([[0.0, 10.0], [20.0, 30.0]]), 0.0, 2.0, 1.0, 1.0)  # centres at x 0.5, 1.5; y 1.5, 0.5
    assert g.height(1.0, 1.0) == pytest.approx(15.0)
    assert g.height(0.5, 1.5) == pytest.approx(0.0) and g.height(1.5, 0.5) == pytest.approx(30.0)
    assert g.height(0.75, 1.0) == pytest.approx(12.5)
    assert g.height(0.2, 1.0) == pytest.approx(10.0)  # the outer half cell holds the edge column's heights
    assert np.isnan(g.height(-0.1, 1.0)) and np.isnan(g.height(1.0, 2.1))


def _pose_arrays(n=30, seed=2):
    rng = np.random.default_rng(seed)
    w, h = np.full(n, 4000.0), np.full(n, 2250.0)  # a 16:9 crop at full resolution
    fx, fy, cx, cy = intrinsics_from_fov(np.full(n, 70.0), np.full(n, 42.0), w, h)
    return dict(x=rng.uniform(-50, 50, n), y=rng.uniform(-50, 50, n), roll=rng.uniform(-5, 5, n),
                pitch=rng.uniform(-90, -45, n), yaw=rng.uniform(-180, 180, n), fx=fx, fy=fy, cx=cx, cy=cy,
                width=w, height=h), rng.uniform(80, 300, n)


def test_on_flat_ground_the_outline_is_todays_quadrilateral():
    p, alt = _pose_arrays()
    quad = footprints(p["x"], p["y"], alt, p["roll"], p["pitch"], p["yaw"], Intrinsics(p["fx"], p["fy"], p["cx"], p["cy"],
                      p["width"], p["height"]), 1e5)
    poly = terrain_footprints(p["x"], p["y"], alt, p["roll"], p["pitch"], p["yaw"], Intrinsics(p["fx"], p["fy"], p["cx"],
                              p["cy"], p["width"], p["height"]), FlatTerrain(0.0), 1e5)
    assert quad.ok.all() and poly.ok.all()
    assert np.abs(poly.corners - quad.corners).max() < 1e-3
    np.testing.assert_allclose(np.abs(polygon_area(poly.outline)), np.abs(polygon_area(quad.corners)), rtol=1e-6)
    boxes = np.column_stack([p["x"] - 60, p["y"] - 60, p["x"] + 60, p["y"] + 60])
    np.testing.assert_allclose(quad_box_iou(poly.outline, np.abs(polygon_area(poly.outline)), boxes),
                               quad_box_iou(quad.corners, np.abs(polygon_area(quad.corners)), boxes), atol=1e-6)


def test_on_a_hill_the_footprint_shrinks_as_the_ground_rises():
    """A nadir camera 300 m above take-off over a 100 m plateau is 200 m above the ground: 2/3 the side."""
    p, _ = _pose_arrays(1)
    p.update(roll=np.zeros(1), pitch=np.full(1, -90.0))
    flat = footprints(p["x"], p["y"], np.full(1, 300.0), p["roll"], p["pitch"], p["yaw"], Intrinsics(p["fx"], p["fy"], p["cx"],
                      p["cy"], p["width"], p["height"]), 1e5)
    plateau = FlatTerrain(100.0)
    poly = terrain_footprints(p["x"], p["y"], np.full(1, 300.0), p["roll"], p["pitch"], p["yaw"], Intrinsics(p["fx"], p["fy"],
                              p["cx"], p["cy"], p["width"], p["height"]), plateau, 1e5)
    ratio = np.sqrt(np.abs(polygon_area(poly.outline)) / np.abs(polygon_area(flat.corners)))
    assert ratio[0] == pytest.approx(2 / 3, rel=1e-6)


def test_outline_points_run_around_the_image_from_its_corners():
    u, v = outline_pixels(np.array([8.0]), np.array([4.0]), 4)
    assert list(zip(u[0, ::4], v[0, ::4])) == [(0, 0), (8, 0), (8, 4), (0, 4)]
    assert list(zip(u[0, :4], v[0, :4])) == [(0, 0), (2, 0), (4, 0), (6, 0)]


def test_altitude_references():
    grid = FunctionTerrain(lambda x, y: 100.0 + 0 * x, res=1.0)
    z, why = camera_heights(np.zeros(4), np.zeros(4), np.array([50.0, 450.0, 300.0, 300.0]),
                            np.array(["agl", "asl", "takeoff", "takeoff"], dtype=object), grid,
                            takeoff_z=np.array([np.nan, np.nan, 40.0, np.nan]))
    assert z[:3].tolist() == [150.0, 450.0, 340.0]
    assert why[:3].tolist() == [None, None, None] and "take-off point" in why[3]


def test_a_dem_in_degrees_is_warped_onto_the_datasets_utm_grid(tmp_path):
    """A DEM in EPSG:4326 whose heights are a plane in UTM metres reads back as that plane."""
    from pyproj import Transformer

    utm = "EPSG:32633"
    to_utm = Transformer.from_crs("EPSG:4326", utm, always_xy=True)
    lon0, lat0, step = 14.9, 40.5, 0.0002
    lon = lon0 + (np.arange(120) + 0.5) * step
    lat = lat0 - (np.arange(120) + 0.5) * step
    x, y = to_utm.transform(*np.meshgrid(lon, lat))
    x_ref, y_ref = to_utm.transform(lon0, lat0)

    def plane(x, y):
        return 200.0 + 0.05 * (x - x_ref) - 0.03 * (y - y_ref)

    heights = plane(x, y).astype(np.float32)
    import rasterio
    from rasterio.transform import from_origin

    path = tmp_path / "dem.tif"
    with rasterio.open(path, "w", driver="GTiff", width=120, height=120, count=1, dtype="float32", crs="EPSG:4326",
                       transform=from_origin(lon0, lat0, step, step)) as dst:
        dst.write(heights, 1)
    cx, cy = to_utm.transform(lon0 + 60 * step, lat0 - 60 * step)
    g = open_dem(path, __import__("pyproj").CRS(utm).to_wkt(), (cx - 500, cy - 500, cx + 500, cy + 500))
    px, py = np.random.default_rng(0).uniform(-400, 400, (2, 200))
    np.testing.assert_allclose(g.height(cx + px, cy + py), plane(cx + px, cy + py), atol=0.05)
    with pytest.raises(Exception, match="covers"):
        open_dem(path, __import__("pyproj").CRS(utm).to_wkt(), (cx - 5000, cy - 500, cx + 500, cy + 500))


def test_a_dem_without_crs_for_a_dataset_with_one_is_refused(tmp_path):
    path = write_geotiff(tmp_path / "dem.tif", np.zeros((8, 8, 3), np.uint8), crs=None)
    with pytest.raises(Exception, match="has no CRS"):
        open_dem(path, __import__("pyproj").CRS("EPSG:32633").to_wkt(), (1000, 4990, 1005, 4995))


def _write_dem(path, heights, x0, y0, res, crs="EPSG:32633"):
    import rasterio
    from rasterio.transform import from_origin

    with rasterio.open(path, "w", driver="GTiff", width=heights.shape[1], height=heights.shape[0], count=1,
                       dtype="float32", crs=crs, transform=from_origin(x0, y0, res, res)) as dst:
        dst.write(heights.astype(np.float32), 1)
    return path


@pytest.fixture(scope="module")
def tiled(tmp_path_factory):
    from .conftest import invoke, smooth_rgb

    tmp = tmp_path_factory.mktemp("terrain")
    src = write_geotiff(tmp / "m.tif", smooth_rgb(256, 256, seed=4), x0=1000.0, y0=5000.0, res=(2.0, 2.0))
    ds = tmp / "ds"
    assert invoke("-q", "tile", src, ds, "--zooms", "1-3", "--tile-size", "64").exit_code == 0
    return tmp, ds


def _pairs_of(ds):
    import pyarrow.parquet as pq

    t = pq.read_table(ds / "pairs.parquet").to_pydict()
    return {(q, k): iou for q, k, iou in zip(t["query_id"], t["tile_id"], t["iou"])}


def test_pair_on_terrain_with_every_altitude_reference(tiled):
    """Over a 100 m plateau, `asl 300` and `takeoff 250 from 50 m` put the camera 200 m above the ground: the
    pairs must be those of `agl 200` on flat ground; a flat DEM at 0 gives the flat pairs."""
    import pyarrow.parquet as pq

    from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses

    from .conftest import invoke

    tmp, ds = tiled
    poses = sample_poses((1100, 4600, 1400, 4900), 30, seed=5, ranges=PoseRanges(alt=(200, 200)))
    flat_csv = tmp / "flat.csv"
    write_poses(flat_csv, poses, overwrite=True)
    assert invoke("-q", "pair", ds, "--poses", flat_csv, "--overwrite").exit_code == 0
    want = _pairs_of(ds)
    assert len(want) > 20
    cells = np.zeros((300, 300))
    zero = _write_dem(tmp / "zero.tif", cells, 900.0, 5100.0, 2.5)
    plateau = _write_dem(tmp / "plateau.tif", cells + 100.0, 900.0, 5100.0, 2.5)
    r = invoke("-q", "pair", ds, "--poses", flat_csv, "--dem", zero, "--overwrite")
    assert r.exit_code == 0, r.output
    got = _pairs_of(ds)
    assert got.keys() == want.keys() and max(abs(got[k] - want[k]) for k in want) < 1e-6
    import csv

    rows = list(csv.DictReader(open(flat_csv)))
    for i, row in enumerate(rows):
        row["alt_ref"] = "asl" if i % 2 else "takeoff"
        row["alt"] = "300" if i % 2 else "250"
        row["takeoff_elevation"] = "50"
    mixed = tmp / "mixed.csv"
    with open(mixed, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    r = invoke("-q", "pair", ds, "--poses", mixed, "--dem", plateau, "--overwrite")
    assert r.exit_code == 0, r.output
    got = _pairs_of(ds)
    assert got.keys() == want.keys() and max(abs(got[k] - want[k]) for k in want) < 1e-6
    q = pq.read_table(ds / "queries.parquet", columns=["alt_ref", "cam_z", "ground_z"]).to_pydict()
    assert set(q["alt_ref"]) == {"asl", "takeoff"} and set(q["cam_z"]) == {300.0} and set(q["ground_z"]) == {100.0}
    r = invoke("validate", ds, "--no-decode")  # the 32-gon footprints and their IoUs check out
    assert r.exit_code == 0 and "0 error(s)" in r.stdout, r.stdout
    # without a DEM those rows cannot be placed: refused, with the reason
    r = invoke("-q", "pair", ds, "--poses", mixed, "--overwrite")
    assert r.exit_code == 1 and "needs --dem" in r.output
    # a DEM that does not cover the map is one line naming it
    small = _write_dem(tmp / "small.tif", cells[:50, :50], 900.0, 5100.0, 2.5)
    r = invoke("-q", "pair", ds, "--poses", flat_csv, "--dem", small, "--overwrite")
    assert r.exit_code == 1 and "small.tif: covers" in r.output


def test_a_view_on_flat_terrain_is_the_flat_renderer(tmp_path):
    from gtauav_build.synth.mosaic import write_mosaic
    from gtauav_build.synth.render import Texture, render_view
    from gtauav_build.tiles.source import open_mosaic

    world = write_mosaic(tmp_path / "w.tif", size=512, gsd=0.5, seed=2)
    with open_mosaic(world) as m:
        tex = Texture.from_mosaic(m)
    fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(60.0, 45.0, 160, 120))
    for pitch, yaw in ((-90.0, 0.0), (-60.0, 35.0)):
        pose = dict(x=500128.0, y=4499872.0, alt=60.0, cam_z=60.0, roll=0.0, pitch=pitch, yaw=yaw, fx=fx, fy=fy,
                    cx=cx, cy=cy)
        flat = render_view(tex, pose, 160, 120).astype(np.float64)
        on = render_view(tex, pose, 160, 120, FlatTerrain(0.0)).astype(np.float64)
        psnr = 10 * np.log10(255.0**2 / max(np.mean((flat - on) ** 2), 1e-12))
        assert psnr > 40, psnr


def test_render_on_a_plateau_sees_what_flat_ground_from_lower_down_sees(tmp_path):
    """`render --dem` over a constant 100 m DEM with alt_ref asl 300 draws the views `render` draws at alt 200."""
    import cv2

    from gtauav_build.synth.mosaic import write_mosaic
    from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses

    from .conftest import invoke

    world = write_mosaic(tmp_path / "w.tif", size=512, gsd=0.5, seed=2)
    bounds = (500000.0 + 40, 4499744.0 + 40, 500256.0 - 40, 4500000.0 - 40)
    poses = sample_poses(bounds, 4, seed=1, ranges=PoseRanges(alt=(60, 60), width=96, height=72))
    flat_csv = tmp_path / "flat.csv"
    write_poses(flat_csv, poses)
    poses["alt"] = poses["alt"] + 100.0
    asl_csv = tmp_path / "asl.csv"
    write_poses(asl_csv, poses)
    dem = _write_dem(tmp_path / "dem.tif", np.full((120, 120), 100.0), 499990.0, 4500010.0, 2.5)
    assert invoke("-q", "render", tmp_path / "a", "--mosaic", world, "--poses", flat_csv).exit_code == 0
    r = invoke("-q", "render", tmp_path / "b", "--mosaic", world, "--poses", asl_csv, "--dem", dem, "--alt-ref", "asl")
    assert r.exit_code == 0, r.output
    for name in poses["image"]:
        a = cv2.imread(str(tmp_path / "a" / "drone" / "images" / name)).astype(np.float64)
        b = cv2.imread(str(tmp_path / "b" / "drone" / "images" / name)).astype(np.float64)
        assert 10 * np.log10(255.0**2 / max(np.mean((a - b) ** 2), 1e-12)) > 40
    r = invoke("-q", "render", tmp_path / "c", "--mosaic", world, "--poses", asl_csv, "--alt-ref", "asl")
    assert r.exit_code == 1 and "needs --dem" in r.output


def test_synthetic_relief_is_a_function_of_position_and_seed(tmp_path):
    import rasterio

    from gtauav_build.synth.relief import relief, write_dem

    whole = write_dem(tmp_path / "a.tif", 400.0, 400.0, (500000.0, 4500000.0), "EPSG:32633", seed=3, res=4.0)
    part = write_dem(tmp_path / "b.tif", 100.0, 100.0, (500200.0, 4499800.0), "EPSG:32633", seed=3, res=4.0)
    with rasterio.open(whole) as a, rasterio.open(part) as b:
        za, zb = a.read(1), b.read(1)
    np.testing.assert_array_equal(za[50:75, 50:75], zb)
    z = relief(np.random.default_rng(0).uniform(0, 1e5, 10_000), np.random.default_rng(1).uniform(0, 1e5, 10_000),
               seed=3, relief_m=120.0, base=10.0)
    assert z.min() >= 10.0 and z.max() <= 130.0 and z.max() - z.min() > 60.0
    assert not np.array_equal(relief(np.arange(5.0), 0, 3), relief(np.arange(5.0), 0, 4))


def test_a_view_is_drawn_again_when_only_its_camera_height_on_the_dem_changes(tmp_path):
    from gtauav_build.synth.mosaic import write_mosaic
    from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses

    from .conftest import invoke

    world = write_mosaic(tmp_path / "w.tif", size=256, gsd=0.5, seed=2)
    poses = sample_poses((500020.0, 4499892.0, 500108.0, 4499980.0), 2, seed=1,
                         ranges=PoseRanges(alt=(30, 30), width=48, height=36))
    write_poses(tmp_path / "p.csv", poses)
    text = (tmp_path / "p.csv").read_text().splitlines()

    def with_alt_ref(value):  # the row's own alt_ref column: the pose digest and --alt-ref stay the same
        (tmp_path / "p.csv").write_text("\n".join([text[0] + ",alt_ref"] + [r + "," + value for r in text[1:]]) + "\n")

    dem = _write_dem(tmp_path / "dem.tif", np.full((60, 60), 10.0), 499990.0, 4500010.0, 2.5)
    args = ["-q", "render", tmp_path / "ds", "--mosaic", world, "--poses", tmp_path / "p.csv", "--dem", dem]
    with_alt_ref("agl")
    assert invoke(*args).exit_code == 0
    view = tmp_path / "ds" / "drone" / "images" / poses["image"][0]
    before = view.read_bytes()
    assert invoke(*args).exit_code == 0 and view.read_bytes() == before  # kept
    with_alt_ref("asl")  # 30 m above the datum: 20 m above this ground
    assert invoke(*args).exit_code == 0 and view.read_bytes() != before


def test_sunlight_by_hand():
    """The shading factor against its closed forms: open flat ground keeps its colour, ground in a block's
    shadow keeps the sky's share, a plane facing toward or away from the sun brightens or darkens by its cosine."""
    from gtauav_build.synth.sunlight import AMBIENT, Sun, shading

    sun = Sun(90.0, 45.0)  # in the east, 45 degrees up
    a, s = AMBIENT, np.sin(np.radians(45))
    flat = a + (1 - a) * s
    xs = np.arange(-60.0, 60.0, 1.0) + 0.5
    block = GridTerrain(np.where((xs >= 0) & (xs <= 20), 10.0, 0.0)[None, :] * np.ones((40, 1)), -60.0, 20.0, 1.0, 1.0)
    got = shading(block, np.array([[-5.0, 0, 0], [-15.0, 0, 0], [10.0, 0, 10.0], [40.0, 0, 0]]), sun)
    assert got == pytest.approx([a / flat, 1.0, 1.0, 1.0], abs=1e-6)
    for g, facing in ((0.5, -1), (-0.5, 1)):  # z = g x: a slope down toward the east faces the sun
        plane = GridTerrain(g * xs[None, :] * np.ones((40, 1)), -60.0, 20.0, 1.0, 1.0)
        cos = (s + facing * 0.5 * s) / np.sqrt(1.25)
        assert shading(plane, np.array([[0.3, 0.2, g * 0.3]]), sun)[0] == pytest.approx((a + (1 - a) * cos) / flat, abs=1e-6)
    assert (shading(FlatTerrain(3.0), np.array([[1.0, 2, 3], [5.0, -4, 3]]), Sun(10.0, 20.0)) == 1.0).all()


def test_a_shaded_view_is_numpys_shading_of_its_pixels_to_the_byte():
    """shade_view's compiled pass against the numpy steps it replaced: shadows from every other pixel of every
    other row, their sunlit share interpolated, shading's factors, shade_image's rounding; on the town, with
    pixels that see no ground."""
    import cv2

    from gtauav_build.geo.camera import rotation
    from gtauav_build.geo.terrain import cast_view, shadowed
    from gtauav_build.synth.sunlight import Sun, shade_image, shade_view, shading

    grid, sun = city_grid(), Sun(135.0, 35.0)
    intr = tuple(float(v) for v in intrinsics_from_fov(80.0, 62.0, 64, 48))
    hits = cast_view(rotation([0.0], [-30.0], [20.0])[0], (0.0, -100.0, 60.0), intr, 64, 48, grid, 1e4)
    xyz = np.concatenate([hits.xy, hits.z[:, None]], 1).reshape(48, 64, 3)
    assert np.isnan(xyz[..., 2]).any() and np.isfinite(xyz[..., 2]).mean() > 0.5  # the sky above the horizon
    img = np.random.default_rng(3).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    coarse = xyz[::2, ::2].reshape(-1, 3)
    lit = np.ones(len(coarse), np.float32)
    ok = np.isfinite(coarse[:, 2])
    lit[ok] = ~shadowed(coarse[ok], sun.towards(), grid)
    u, v = np.meshgrid(np.arange(64, dtype=np.float32) / 2, np.arange(48, dtype=np.float32) / 2)
    share = cv2.remap(lit.reshape(24, 32), u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    want = shade_image(img, shading(grid, xyz.reshape(-1, 3), sun, share.reshape(-1)).reshape(48, 64))
    got = shade_view(img, grid, xyz, sun)
    assert np.array_equal(got, want) and (got < img).any() and (got > img).any()  # shadows and sunlit slopes


def test_render_lights_views_by_each_views_sun(tmp_path):
    import pyarrow.parquet as pq

    from gtauav_build.synth.mosaic import write_mosaic
    from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses

    from .conftest import invoke

    world = write_mosaic(tmp_path / "w.tif", size=256, gsd=0.5, seed=2)
    poses = sample_poses((500020.0, 4499892.0, 500108.0, 4499980.0), 3, seed=1,
                         ranges=PoseRanges(alt=(30, 30), width=48, height=36))
    write_poses(tmp_path / "p.csv", poses)
    z = np.zeros((60, 60))
    z[20:30, 30:34] = 12.0  # a tower that casts a shadow
    dem = _write_dem(tmp_path / "dem.tif", z, 499990.0, 4500010.0, 2.5)
    args = ["-q", "render", tmp_path / "ds", "--mosaic", world, "--poses", tmp_path / "p.csv"]
    refused = invoke(*args, "--sun", "90,30")
    assert refused.exit_code != 0 and "needs --dem" in refused.output
    assert invoke(*args, "--dem", dem).exit_code == 0  # --sun random, seeded by --seed and the row
    table = pq.read_table(tmp_path / "ds" / "drone" / "renders.parquet").to_pydict()
    first = list(zip(table["sun_azimuth"], table["sun_elevation"]))
    assert len(set(first)) == 3 and all(20 <= e <= 70 for _, e in first)
    views = sorted((tmp_path / "ds" / "drone" / "images").iterdir())
    before = [v.read_bytes() for v in views]
    assert invoke(*args, "--dem", dem, "--sun", "90,30").exit_code == 0
    assert all(v.read_bytes() != b for v, b in zip(views, before))  # another sun: drawn again
    table = pq.read_table(tmp_path / "ds" / "drone" / "renders.parquet").to_pydict()
    assert set(zip(table["sun_azimuth"], table["sun_elevation"])) == {(90.0, 30.0)}


def test_a_true_ortho_darkens_a_towers_shadow_by_the_skys_share(tmp_path):
    """synth ortho: a 20 m tower with the sun in the south at 45 degrees shades the ground north of it for 20 m;
    there each colour is times AMBIENT / (AMBIENT + (1 - AMBIENT) sin 45), elsewhere on flat ground unchanged."""
    import rasterio

    from gtauav_build.synth.mosaic import write_mosaic
    from gtauav_build.synth.sunlight import AMBIENT

    from .conftest import invoke

    world = write_mosaic(tmp_path / "w.tif", size=128, gsd=0.5, seed=3)  # 64 m a side from (500000, 4500000)
    z = np.zeros((32, 32))
    z[20:24, 14:18] = 20.0  # 2 m cells: the tower covers x 28-36 m, y 40-48 m south of the north edge
    dem = _write_dem(tmp_path / "dem.tif", z, 500000.0, 4500000.0, 2.0)
    out = tmp_path / "sat.tif"
    assert invoke("-q", "synth", "ortho", world, out, "--dem", dem, "--sun", "180,45").exit_code == 0
    with rasterio.open(world) as a, rasterio.open(out) as b:
        assert (a.transform, a.crs, a.count) == (b.transform, b.crs, b.count)
        before, after = a.read().astype(float), b.read().astype(float)
    ratio = AMBIENT / (AMBIENT + (1 - AMBIENT) * np.sin(np.radians(45)))
    rows, cols = np.mgrid[0:128, 0:128]
    x, y = (cols + 0.5) * 0.5, (rows + 0.5) * 0.5  # metres east of the west edge, south of the north edge
    shadow = (x > 31) & (x < 33) & (y > 22) & (y < 37)  # north of the tower, clear of its ramps and the lift
    open_ground = (y > 50) | (x < 20) | (x > 44)
    assert np.abs(after[:, shadow] - before[:, shadow] * ratio).max() <= 1.0
    assert (after[:, open_ground] == before[:, open_ground]).all()


def test_render_on_a_dsm_measures_altitudes_from_the_dem(tmp_path):
    """Rays meet --dsm; --dem measures the altitudes. A tower under the camera but out of its view, in the DSM
    only, leaves the view drawn with --dem alone unchanged when --dsm adds it; from the DSM alone the camera would
    stand 30 m higher, above the tower, and its view changes."""
    from gtauav_build.synth.mosaic import write_mosaic

    from .conftest import invoke

    world = write_mosaic(tmp_path / "w.tif", size=512, gsd=0.5, seed=2)  # 256 m from (500000, 4500000)
    x, y = 500128.0, 4499872.0  # the mosaic's centre; looking north, 50-70 degrees down
    (tmp_path / "p.csv").write_text("image,x,y,alt,roll,pitch,yaw,hfov,vfov,width,height\n"
                                    f"v.png,{x},{y},40,0,-60,0,26,20,48,36\n")
    ground = np.full((120, 120), 5.0)
    tower = ground.copy()
    col, row = int((x - 499990.0) / 2.5), int((4500010.0 - y) / 2.5)
    tower[row - 1:row + 2, col - 1:col + 2] = 35.0  # under the camera, which looks 50-70 degrees down: past it
    dem = _write_dem(tmp_path / "dem.tif", ground, 499990.0, 4500010.0, 2.5)
    dsm = _write_dem(tmp_path / "dsm.tif", tower, 499990.0, 4500010.0, 2.5)
    args = ["-q", "render", "--mosaic", world, "--poses", tmp_path / "p.csv", "--sun", "none"]
    views = {}
    for name, extra in (("dem", ["--dem", dem]), ("both", ["--dem", dem, "--dsm", dsm]), ("dsm", ["--dsm", dsm])):
        assert invoke(args[0], args[1], tmp_path / name, *args[2:], *extra).exit_code == 0
        views[name] = (tmp_path / name / "drone" / "images" / "v.png").read_bytes()
    assert views["both"] == views["dem"] and views["dsm"] != views["dem"]
