"""Rays on a DEM grid in the dataset's own CRS, compiled (numba): the case that dominates pairing, rendering
and shading.

Each ray starts as terrain._start starts it (the same ends for rays pointing up, from a camera off the grid or
below it, and the same skip down to the grid's highest cell), then geo/heightfield.py meets it with the grid
exactly; heights are GridTerrain.height's bilinear interpolation, operation for operation (tests/test_terrain.py
checks both against numpy's). A view's rays are cast a block of pixels at a time: the block's cone of rays is
above the grid down to a height its box on the maximum pyramid bounds, so each ray starts its walk where it
comes down to that height, a level above the ground, instead of descending from the grid's top (the same points
to the bit; a ray walked 17 pyramid nodes on the second world's DSM, 8 from its block's bound). The kernels
release the GIL, so render's threads cast their views side by side. Only terrain.py imports this module, and only for such a grid.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .heightfield import domain_exit, first_hit, range_max, square_entry
from .ray_status import BELOW, FAR, HIT, LOST, UNCOVERED, UP

# numba's cache notices only a change to this file: the files whose kernels and constants these kernels compile in,
# each with its digest (tests/test_layers.py keeps them true), so that a change there changes this file too and
# its cached kernels compile again instead of keeping the old code
KERNEL_SOURCES = {"heightfield.py": "5730af0204d48a46", "ray_status.py": "4a3d24cecf066434"}

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")  # IEEE division: no zero checks in the loop
_inline = numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")  # the per-step functions, in their callers
BLOCK = 8  # a view's rays are cast in blocks of BLOCK x BLOCK pixels that share one bound on where they can land
BOUND_NODES = 64  # at most this many pyramid nodes read for one bound (a coarser level for a wider box)
BOUND_ROUNDS = 8  # rounds of a block's bound before it gives up (and its rays start at the grid's top)
NEAR_LEVEL = 1  # the pyramid level a ray starts its walk at from its block's bound


@_inline
def _height_at(z, c, r):
    """GridTerrain.height at cell-centre coordinates (c, r): column and row, 0 at the first cell's centre."""
    return _interpolate(z, c, r) if _on_grid(z, c, r) else np.nan


@_inline
def _on_grid(z, c, r):
    """Whether (c, r) is within the grid's coverage, its outer half cells included (False for NaN)."""
    rows, cols = z.shape
    return c >= -0.5 and r >= -0.5 and c <= cols - 0.5 and r <= rows - 0.5


@_inline
def _interpolate(z, c, r):
    """_height_at at a point (c, r) known to be on the grid."""
    rows, cols = z.shape
    ci = min(max(math.floor(c), 0.0), cols - 2.0)
    ri = min(max(math.floor(r), 0.0), rows - 2.0)
    fc = min(max(c - ci, 0.0), 1.0)
    fr = min(max(r - ri, 0.0), 1.0)
    i, j = int(ri), int(ci)
    top = z[i, j] * (1 - fc) + z[i, j + 1] * fc
    bottom = z[i + 1, j] * (1 - fc) + z[i + 1, j + 1] * fc
    return top * (1 - fr) + bottom * fr


@_inline
def _covered(z, finite, c, r):
    """Whether _height_at(z, c, r) is a number: on a grid whose heights are all finite (``finite``), whether (c, r)
    is on it, without interpolating."""
    return _on_grid(z, c, r) if finite else not math.isnan(_height_at(z, c, r))


@_inline
def _start(z, finite, x0, y0, cell_x, cell_y, top, ox, oy, oz, dx, dy, dz, t_max, clearance):
    """terrain._start for one ray from a camera ``clearance`` above the grid (its oz - _height_at): (where its walk
    starts, HIT or why the ray ends here)."""
    if dz >= 0:
        return 0.0, UP
    if math.isnan(clearance):
        return 0.0, UNCOVERED
    if clearance <= 0:
        return 0.0, BELOW
    t = 0.0
    if not math.isnan(top):  # where the ray comes down to the grid's highest cell
        t = min(max((oz - top) / -dz, 0.0), t_max)
        if t > 0 and not _covered(z, finite, (ox + t * dx - x0) / cell_x - 0.5, (y0 - (oy + t * dy)) / cell_y - 0.5):
            return t, LOST
    return t, HIT


@_inline
def _camera(z, x0, y0, cell_x, cell_y, ox, oy, oz):
    """What every ray from camera (ox, oy, oz) shares: its clearance above the grid (NaN off it), its cell-centre
    coordinates c0, r0."""
    c0, r0 = (ox - x0) / cell_x - 0.5, (y0 - oy) / cell_y - 0.5
    return oz - _height_at(z, c0, r0), c0, r0


@_inline
def _cast_one(z, finite, x0, y0, cell_x, cell_y, top, pyr, offsets, lrows, lcols, ox, oy, oz, camera, dx, dy, dz,
              t_max, floor_z, out_xyz, status, k):
    """One ray (unit direction) from a camera (``camera``: _camera's) met with the grid: its status and ground
    point into row k of the outputs. Where ``floor_z`` (not NaN) bounds the ray, the grid is below it wherever
    the ray is above it: the walk starts at the square the ray is in as it comes down to it, a level above the
    ground, with that square's entry t (the very t the walk from the top would reach its patch with, so the point
    is the same to the bit)."""
    rows, cols = z.shape
    clearance, c0, r0 = camera
    t, state = _start(z, finite, x0, y0, cell_x, cell_y, top, ox, oy, oz, dx, dy, dz, t_max, clearance)
    if state == HIT:
        dc, dr = dx / cell_x, -dy / cell_y
        t_grid = domain_exit(rows, cols, c0, r0, dc, dr)
        level = len(offsets) - 1
        t_floor = (oz - floor_z) / -dz
        t_floor -= 1e-6 * (1.0 + abs(t_floor))  # a hair short: the square is the one the ray is in, not the next
        if t_floor > t:
            t, level = max(t, square_entry(c0, r0, dc, dr, t_floor, rows, cols)), min(NEAR_LEVEL, level)
        state, t = first_hit(z, pyr, offsets, lrows, lcols, c0, r0, dc, dr, oz, dz, t, min(t_max, t_grid), level)
        if state == FAR and t_grid < t_max:
            state = LOST  # it left the grid before --max-range
    status[k] = state
    if state == HIT:
        out_xyz[k, 0], out_xyz[k, 1], out_xyz[k, 2] = ox + t * dx, oy + t * dy, oz + t * dz
    else:
        out_xyz[k, 0], out_xyz[k, 1], out_xyz[k, 2] = np.nan, np.nan, np.nan


@_jit
def _march(o, d, t_max, z, finite, x0, y0, cell_x, cell_y, top, pyr, offsets, lrows, lcols, out_xyz, status):
    for k in range(o.shape[0]):
        ox, oy, oz = o[k, 0], o[k, 1], o[k, 2]
        _cast_one(z, finite, x0, y0, cell_x, cell_y, top, pyr, offsets, lrows, lcols, ox, oy, oz,
                  _camera(z, x0, y0, cell_x, cell_y, ox, oy, oz), d[k, 0], d[k, 1], d[k, 2], t_max[k], np.nan,
                  out_xyz, status, k)


@_inline
def _pixel_ray(rot, intrinsics, u, v):
    """The unit direction of pixel centre (u + 1/2, v + 1/2): camera-frame ((u - cx) / fx, (v - cy) / fy, 1)
    turned by ``rot``, normalised."""
    fx, fy, cx, cy = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3]
    return _turned_ray(rot, (u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy)


@_inline
def _turned_ray(rot, ru, rv):
    """The unit direction of camera-frame ray (ru, rv, 1) turned by ``rot``."""
    ex = ru * rot[0, 0] + rv * rot[0, 1] + rot[0, 2]
    ey = ru * rot[1, 0] + rv * rot[1, 1] + rot[1, 2]
    ez = ru * rot[2, 0] + rv * rot[2, 1] + rot[2, 2]
    n = math.sqrt(ex * ex + ey * ey + ez * ez)
    return ex / n, ey / n, ez / n


@_jit
def _block_floor(rot, origin, intrinsics, u0, v0, u1, v1, top, x0, y0, cell_x, cell_y, pyr, offsets, lrows, lcols,
                 rows, cols):
    """A height below which the rays of pixels u0..u1 x v0..v1 first meet the grid (NaN: none found).

    Every such ray lies in the cone of the four corner pixels' rays (a pixel's camera-frame ray is affine in u
    and v), so between heights zb and top it lies in the box around the eight points where the corner rays cross
    those heights. zb is bound when the grid's highest point in that box is at most zb: raised to that highest
    point until it holds (each round's box holds the last one's)."""
    ox, oy, oz = origin[0], origin[1], origin[2]
    corners = np.empty((4, 3))
    for i, (u, v) in enumerate(((u0, v0), (u1, v0), (u0, v1), (u1, v1))):
        dx, dy, dz = _pixel_ray(rot, intrinsics, u, v)
        if not dz < 0:
            return np.nan
        corners[i, 0], corners[i, 1], corners[i, 2] = dx, dy, dz
    zb = top
    for _ in range(BOUND_ROUNDS):
        c_lo, c_hi, r_lo, r_hi = math.inf, -math.inf, math.inf, -math.inf
        for i in range(4):
            for h in (zb, top):
                s = (h - oz) / corners[i, 2]
                c = (ox + s * corners[i, 0] - x0) / cell_x - 0.5
                r = (y0 - (oy + s * corners[i, 1])) / cell_y - 0.5
                c_lo, c_hi, r_lo, r_hi = min(c_lo, c), max(c_hi, c), min(r_lo, r), max(r_hi, r)
        pad = 1e-6 * (1.0 + abs(c_lo) + abs(c_hi) + abs(r_lo) + abs(r_hi))
        highest = range_max(pyr, offsets, lrows, lcols, c_lo - pad, c_hi + pad, r_lo - pad, r_hi + pad, rows, cols,
                            BOUND_NODES)
        if highest <= zb and zb < top:
            return zb
        if not highest < top:  # as high as the grid's top (or no data in the box): nothing gained
            return np.nan
        zb = max(highest, -1e300)
    return np.nan


@_jit
def _view(rot, origin, intrinsics, width, height, max_range, z, finite, x0, y0, cell_x, cell_y, top, pyr, offsets,
          lrows, lcols, bounds, out_xyz, status):
    """Every pixel centre's ray of one view (_pixel_ray), its reach max_range over its horizontal speed, cast as
    _march casts it, a BLOCK x BLOCK block of pixels at a time from the block's floor when ``bounds``."""
    rows, cols = z.shape
    camera = _camera(z, x0, y0, cell_x, cell_y, origin[0], origin[1], origin[2])
    # _pixel_ray's camera-frame coordinates, once per column and row
    ru = (np.arange(width) + 0.5 - intrinsics[2]) / intrinsics[0]
    rv = (np.arange(height) + 0.5 - intrinsics[3]) / intrinsics[1]
    for v0 in range(0, height, BLOCK):
        for u0 in range(0, width, BLOCK):
            v1, u1 = min(v0 + BLOCK, height) - 1, min(u0 + BLOCK, width) - 1
            floor_z = np.nan
            if bounds and not math.isnan(top):
                floor_z = _block_floor(rot, origin, intrinsics, u0, v0, u1, v1, top, x0, y0, cell_x, cell_y, pyr,
                                       offsets, lrows, lcols, rows, cols)
            for v in range(v0, v1 + 1):
                for u in range(u0, u1 + 1):
                    dx, dy, dz = _turned_ray(rot, ru[u], rv[v])
                    hxy = math.hypot(dx, dy)
                    t_max = max_range / hxy if hxy > 0 else math.inf
                    _cast_one(z, finite, x0, y0, cell_x, cell_y, top, pyr, offsets, lrows, lcols, origin[0],
                              origin[1], origin[2], camera, dx, dy, dz, t_max, floor_z, out_xyz, status, v * width + u)


def view_points(grid, rot: np.ndarray, origin, intrinsics, width: int, height: int, max_range: float,
                bounds: bool = True):
    """Where every pixel centre of one view meets ``grid`` (a GridTerrain in the dataset's CRS, 2 x 2 cells or
    more): cast's march with the rays made in the kernel (no per-pixel arrays of directions).

    Args:
        grid: the terrain.
        rot: (3, 3) the camera -> world rotation (geo/camera.rotation).
        origin: the camera's (x, y, z).
        intrinsics: (fx, fy, cx, cy) in pixels of this view's size.
        width, height: the view's size.
        max_range: metres sideways past which a ray misses.
        bounds: start each block of pixels' rays from its bound (False: every ray from the grid's top, the same
            points to the bit, slower; for tests).

    Returns:
        (xyz, status): (height * width, 3) ground points in row-major pixel order (NaN where status is not HIT),
        and how each ray ended.
    """
    m = width * height
    xyz, status = np.empty((m, 3)), np.empty(m, np.int8)  # the kernel writes every row
    top = grid.top()
    f64 = np.float64
    z, x0, y0, cx, cy, pyr, offsets, lrows, lcols = _grid_args(grid)
    _view(np.ascontiguousarray(rot, f64), np.asarray(origin, f64), np.asarray(intrinsics, f64), int(width),
          int(height), float(max_range), z, grid.all_finite(), x0, y0, cx, cy, np.nan if top is None else float(top),
          pyr, offsets, lrows, lcols, bool(bounds), xyz, status)
    return xyz, status


@_jit
def _blocked(o, s, top, z, x0, y0, cell_x, cell_y, pyr, offsets, lrows, lcols, tol, status):
    rows, cols = z.shape
    dx, dy, dz = s[0], s[1], s[2]
    for k in range(o.shape[0]):
        ox, oy, oz = o[k, 0], o[k, 1], o[k, 2]
        c0, r0, dc, dr = (ox - x0) / cell_x - 0.5, (y0 - oy) / cell_y - 0.5, dx / cell_x, -dy / cell_y
        c = oz - _height_at(z, c0, r0)
        if math.isnan(c):
            status[k] = LOST
        elif c <= tol:
            status[k] = HIT
        else:
            t_end = min(max((top - oz) / dz, 0.0), domain_exit(rows, cols, c0, r0, dc, dr))
            status[k] = first_hit(z, pyr, offsets, lrows, lcols, c0, r0, dc, dr, oz, dz, 0.0, t_end, 0)[0]


def blocked(o, towards, grid, tol: float) -> np.ndarray:
    """How rays from points toward a far light end: HIT where one meets ``grid`` before it rises above the grid's
    top (or starts within ``tol`` of it), LOST where it starts off the grid.

    Args:
        o: (M, 3) origins.
        towards: (3,) the unit direction to the light, upward.
        grid: the GridTerrain (the dataset's CRS, 2 x 2 cells or more), its top known.
        tol: metres: an origin this close above the ground is in its shadow.

    Returns:
        (M,) int8 terrain codes.
    """
    status = np.zeros(len(o), np.int8)
    _blocked(np.ascontiguousarray(o, np.float64), np.ascontiguousarray(towards, np.float64), float(grid.top()),
             *_grid_args(grid), float(tol), status)
    return status


@_jit
def _heights(z, x0, y0, cell_x, cell_y, x, y, out):
    for k in range(x.shape[0]):
        out[k] = _height_at(z, (x[k] - x0) / cell_x - 0.5, (y0 - y[k]) / cell_y - 0.5)


def heights(grid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """GridTerrain.height of a grid in the dataset's CRS (2 x 2 cells or more), compiled.

    Args:
        grid: the GridTerrain.
        x, y: points, arrays of one shape.

    Returns:
        Bilinear heights of that shape; NaN off the grid or where a needed cell has no data.
    """
    x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
    out = np.empty(x.size)
    _heights(*_grid_args(grid)[:5], np.ascontiguousarray(x).reshape(-1), np.ascontiguousarray(y).reshape(-1), out)
    return out.reshape(x.shape)


@_jit
def _facing(z, x0, y0, cell_x, cell_y, x, y, s, e, out):
    rows, cols = z.shape
    # a point this far inside the grid (cell-centre units) has its four neighbours e either side on it, rounding
    # of their coordinates included: _height_at's bounds need no checking there
    mc, mr = e / abs(cell_x) * (1 + 1e-6) + 1e-6, e / abs(cell_y) * (1 + 1e-6) + 1e-6
    for k in range(x.shape[0]):
        xa, xb, ya, yb = x[k] + e, x[k] - e, y[k] + e, y[k] - e
        r, c = (y0 - y[k]) / cell_y - 0.5, (x[k] - x0) / cell_x - 0.5
        ca, cb = (xa - x0) / cell_x - 0.5, (xb - x0) / cell_x - 0.5
        ra, rb = (y0 - ya) / cell_y - 0.5, (y0 - yb) / cell_y - 0.5
        if c - mc >= -0.5 and r - mr >= -0.5 and c + mc <= cols - 0.5 and r + mr <= rows - 0.5:
            # spelled out twice: one helper choosing by a flag measured 1.2x slower (the choice stayed in the loop)
            gx = (_interpolate(z, ca, r) - _interpolate(z, cb, r)) / (2 * e)
            gy = (_interpolate(z, c, ra) - _interpolate(z, c, rb)) / (2 * e)
        else:
            gx = (_height_at(z, ca, r) - _height_at(z, cb, r)) / (2 * e)
            gy = (_height_at(z, c, ra) - _height_at(z, c, rb)) / (2 * e)
        gx = 0.0 if math.isnan(gx) else gx
        gy = 0.0 if math.isnan(gy) else gy
        out[k] = (s[2] - gx * s[0] - gy * s[1]) / math.sqrt(1.0 + gx * gx + gy * gy)


def facing(grid, x: np.ndarray, y: np.ndarray, s: np.ndarray, e: float) -> np.ndarray:
    """terrain.surface_facing on a grid in the dataset's CRS, compiled: n . s from central differences ``e`` either
    side of each point, operation for operation as the numpy form.

    Args:
        grid: the GridTerrain.
        x, y: (M,) points.
        s: (3,) a unit vector.
        e: metres either side.

    Returns:
        (M,) cosines (the normal straight up where a difference reaches off the grid).
    """
    out = np.empty(len(x))
    _facing(*_grid_args(grid)[:5], np.ascontiguousarray(x, np.float64), np.ascontiguousarray(y, np.float64),
            np.ascontiguousarray(s, np.float64), float(e), out)
    return out


def _grid_args(grid) -> tuple:
    """The grid as the kernels take it: heights, west and north edges, cell sizes, maximum pyramid."""
    return (np.ascontiguousarray(grid.z, np.float64), float(grid.x0), float(grid.y0), float(grid.cell_x),
            float(grid.cell_y), *grid.max_pyramid())


def cast(o, d, t_max, grid):
    """Rays met with ``grid`` (a GridTerrain in the dataset's CRS, 2 x 2 cells or more), as terrain.cast_rays:
    exactly, on the bilinear patches (geo/heightfield.py).

    Args:
        o, d: (M, 3) origins and unit directions.
        t_max: (M,) the farthest each ray may go.
        grid: the terrain.

    Returns:
        (xyz, status): each ray's ground point (NaN where status is not HIT), and how it ended (terrain's codes).
    """
    m = len(o)
    xyz, status = np.empty((m, 3)), np.empty(m, np.int8)  # the kernel writes every row
    top = grid.top()
    f64 = np.float64
    z, x0, y0, cx, cy, pyr, offsets, lrows, lcols = _grid_args(grid)
    _march(np.ascontiguousarray(o, f64), np.ascontiguousarray(d, f64), np.ascontiguousarray(t_max, f64), z,
           grid.all_finite(), x0, y0, cx, cy, np.nan if top is None else float(top), pyr, offsets, lrows, lcols, xyz,
           status)
    return xyz, status
