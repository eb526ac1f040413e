"""The sphere-tracing march of geo/terrain.py, compiled (numba) for the case that dominates rendering: a DEM
grid in the dataset's own CRS.

Each ray runs its own loop to its own end, so nothing is spent on the bookkeeping of which rays are still
marching (numpy's version spends most of its time there). The arithmetic is terrain.py's, operation for
operation: GridTerrain.height's bilinear interpolation, the block slope bound, and _march's step, end tests and
bisection; tests/test_terrain.py checks that the two give the same points. The kernel releases the GIL, so
render's threads march their views side by side. Only terrain.py imports this module, and only for such a grid.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .terrain import BELOW, FAR, GRAZING, HIT, LOST, SLOPE_BLOCK, UNCOVERED, UP

_jit = numba.njit(cache=True, nogil=True)
_inline = numba.njit(cache=True, nogil=True, inline="always")  # the per-step functions, in their callers


@_inline
def _height_at(z, c, r):
    """GridTerrain.height at cell-centre coordinates (c, r): column and row, 0 at the first cell's centre."""
    rows, cols = z.shape
    if not (c >= -0.5 and r >= -0.5 and c <= cols - 0.5 and r <= rows - 0.5):
        return np.nan
    ci = min(max(math.floor(c), 0.0), cols - 2.0)
    ri = min(max(math.floor(r), 0.0), rows - 2.0)
    fc = min(max(c - ci, 0.0), 1.0)
    fr = min(max(r - ri, 0.0), 1.0)
    i, j = int(ri), int(ci)
    top = z[i, j] * (1 - fc) + z[i, j + 1] * fc
    bottom = z[i + 1, j] * (1 - fc) + z[i + 1, j + 1] * fc
    return top * (1 - fr) + bottom * fr


@_inline
def _block_slope(blocks, c, r):
    """GridTerrain.slope_near's bound at cell-centre coordinates (c, r)."""
    bc = 0.0 if math.isnan(c) else c // SLOPE_BLOCK
    br = 0.0 if math.isnan(r) else r // SLOPE_BLOCK
    return blocks[int(min(max(br, 0.0), blocks.shape[0] - 1.0)), int(min(max(bc, 0.0), blocks.shape[1] - 1.0))]


@_jit
def _start(z, x0, y0, cell_x, cell_y, top, ox, oy, oz, dx, dy, dz, t_max):
    """terrain._start for one ray: (t, clearance, cell column and row there, HIT or why the ray ends here)."""
    c_col, c_row = (ox - x0) / cell_x - 0.5, (y0 - oy) / cell_y - 0.5
    c = oz - _height_at(z, c_col, c_row)
    if dz >= 0:
        return 0.0, c, c_col, c_row, UP
    if math.isnan(c):
        return 0.0, c, c_col, c_row, UNCOVERED
    if c <= 0:
        return 0.0, c, c_col, c_row, BELOW
    t = 0.0
    if not math.isnan(top):  # where the ray comes down to the grid's highest cell
        t = min(max((oz - top) / -dz, 0.0), t_max)
        if t > 0:
            c_col, c_row = (ox + t * dx - x0) / cell_x - 0.5, (y0 - (oy + t * dy)) / cell_y - 0.5
            c = (oz + t * dz) - _height_at(z, c_col, c_row)
            if math.isnan(c):
                return t, c, c_col, c_row, LOST
    return t, c, c_col, c_row, HIT


@_inline
def _trace(z, x0, y0, cell_x, cell_y, blocks, reach, tol, max_steps, ox, oy, oz, dx, dy, dz, h, t, c, c_col, c_row,
           t_max):
    """terrain._march's steps for one ray with the local slope bound, each point's cell coordinates used twice:
    (how it ended, and the bracket [lo, hi] of its ground point where it is HIT)."""
    for _ in range(max_steps):
        rate = -dz + _block_slope(blocks, c_col, c_row) * h  # how fast the clearance can shrink per metre
        step = c / rate if rate > 0 else math.inf
        if h > 0:
            step = min(step, reach / h)
        t_new = min(t + step, t_max)
        c_col, c_row = (ox + t_new * dx - x0) / cell_x - 0.5, (y0 - (oy + t_new * dy)) / cell_y - 0.5
        c_new = (oz + t_new * dz) - _height_at(z, c_col, c_row)
        if math.isnan(c_new):
            return LOST, 0.0, 0.0
        if c_new <= tol:  # within tol from above: met where it is; below: a bracket to bisect
            return HIT, (t_new if c_new > 0 else t), t_new
        if t_new >= t_max:
            return FAR, 0.0, 0.0
        t, c = t_new, c_new
    return GRAZING, 0.0, 0.0


@_jit
def _march(o, d, t_max, hxy, z, x0, y0, cell_x, cell_y, blocks, top, reach, tol, bisections, max_steps, out_xyz,
           status):
    for k in range(o.shape[0]):
        ox, oy, oz, dx, dy, dz = o[k, 0], o[k, 1], o[k, 2], d[k, 0], d[k, 1], d[k, 2]
        t, c, c_col, c_row, state = _start(z, x0, y0, cell_x, cell_y, top, ox, oy, oz, dx, dy, dz, t_max[k])
        if state == HIT:
            state, lo, hi = _trace(z, x0, y0, cell_x, cell_y, blocks, reach, tol, max_steps, ox, oy, oz, dx, dy, dz,
                                   hxy[k], t, c, c_col, c_row, t_max[k])
        status[k] = state
        if state != HIT:
            continue
        if lo < hi:
            a, b = lo, hi
            for _ in range(bisections):
                mid = (a + b) / 2
                m_col, m_row = (ox + mid * dx - x0) / cell_x - 0.5, (y0 - (oy + mid * dy)) / cell_y - 0.5
                if (oz + mid * dz) - _height_at(z, m_col, m_row) <= 0:
                    b = mid
                else:
                    a = mid
            hi = b
        out_xyz[k, 0], out_xyz[k, 1], out_xyz[k, 2] = ox + hi * dx, oy + hi * dy, oz + hi * dz


@_jit
def _blocked(o, s, top, z, x0, y0, cell_x, cell_y, blocks, reach, tol, max_steps, status):
    dx, dy, dz = s[0], s[1], s[2]
    h = math.hypot(dx, dy)
    for k in range(o.shape[0]):
        ox, oy, oz = o[k, 0], o[k, 1], o[k, 2]
        c_col, c_row = (ox - x0) / cell_x - 0.5, (y0 - oy) / cell_y - 0.5
        c = oz - _height_at(z, c_col, c_row)
        if math.isnan(c):
            status[k] = LOST
        elif c <= tol:
            status[k] = HIT
        else:
            status[k] = _trace(z, x0, y0, cell_x, cell_y, blocks, reach, tol, max_steps, ox, oy, oz, dx, dy, dz, h,
                               0.0, c, c_col, c_row, max((top - oz) / dz, 0.0))[0]


def blocked(o, towards, grid, tol: float, max_steps: int) -> np.ndarray:
    """How rays from points toward a far light end, as terrain.shadowed marches them: HIT where one meets
    ``grid`` before it rises above the grid's top (or starts within ``tol`` of it), LOST where it starts off it.

    Args:
        o: (M, 3) origins.
        towards: (3,) the unit direction to the light, upward.
        grid: the GridTerrain (the dataset's CRS, 2 x 2 cells or more), its top known.
        tol, max_steps: as cast_rays'.

    Returns:
        (M,) int8 terrain codes.
    """
    status = np.zeros(len(o), np.int8)
    _blocked(np.ascontiguousarray(o, np.float64), np.ascontiguousarray(towards, np.float64), float(grid.top()),
             *_grid_args(grid), _reach(grid), float(tol), int(max_steps), status)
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


def _grid_args(grid) -> tuple:
    """The grid as the kernels take it: heights, west and north edges, cell sizes, block slopes."""
    return (np.ascontiguousarray(grid.z, np.float64), float(grid.x0), float(grid.y0), float(grid.cell_x),
            float(grid.cell_y), grid._block_slopes())


def _reach(grid) -> float:
    return float(SLOPE_BLOCK * min(grid.cell_x, grid.cell_y))


def cast(o, d, t_max, hxy, grid, tol: float, bisections: int, max_steps: int):
    """Rays met with ``grid`` (a GridTerrain in the dataset's CRS, 2 x 2 cells or more), as terrain.cast_rays.

    Args:
        o, d: (M, 3) origins and unit directions.
        t_max: (M,) the farthest each ray may go.
        hxy: (M,) each direction's horizontal length.
        grid: the terrain.
        tol, bisections, max_steps: as cast_rays'.

    Returns:
        (xyz, status): each ray's ground point (NaN where status is not HIT), and how its march ended (terrain's
        codes).
    """
    m = len(o)
    xyz, status = np.full((m, 3), np.nan), np.zeros(m, np.int8)
    top = grid.top()
    f64 = np.float64
    _march(np.ascontiguousarray(o, f64), np.ascontiguousarray(d, f64), np.ascontiguousarray(t_max, f64),
           np.ascontiguousarray(hxy, f64), *_grid_args(grid), np.nan if top is None else float(top), _reach(grid),
           float(tol), int(bisections), int(max_steps), xyz, status)
    return xyz, status
