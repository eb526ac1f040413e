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


@_jit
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


@_jit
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


@_jit
def _march(o, d, t_max, hxy, z, x0, y0, cell_x, cell_y, blocks, top, reach, tol, bisections, max_steps, out_xyz,
           status):
    for k in range(o.shape[0]):
        ox, oy, oz, dx, dy, dz = o[k, 0], o[k, 1], o[k, 2], d[k, 0], d[k, 1], d[k, 2]
        h = hxy[k]
        t, c, c_col, c_row, state = _start(z, x0, y0, cell_x, cell_y, top, ox, oy, oz, dx, dy, dz, t_max[k])
        if state != HIT:
            status[k] = state
            continue
        # the march (terrain._march with the local slope bound), each point's cell coordinates used twice
        lo, hi = 0.0, 0.0
        state = GRAZING
        for _ in range(max_steps):
            step = c / (-dz + _block_slope(blocks, c_col, c_row) * h)
            if h > 0:
                step = min(step, reach / h)
            t_new = min(t + step, t_max[k])
            c_col, c_row = (ox + t_new * dx - x0) / cell_x - 0.5, (y0 - (oy + t_new * dy)) / cell_y - 0.5
            c_new = (oz + t_new * dz) - _height_at(z, c_col, c_row)
            if math.isnan(c_new):
                state = LOST
                break
            if c_new <= tol:  # within tol from above: met where it is; below: a bracket to bisect
                lo = t_new if c_new > 0 else t
                hi = t_new
                state = HIT
                break
            if t_new >= t_max[k]:
                state = FAR
                break
            t, c = t_new, c_new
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
           np.ascontiguousarray(hxy, f64), np.ascontiguousarray(grid.z, f64), float(grid.x0), float(grid.y0),
           float(grid.cell_x), float(grid.cell_y), grid._block_slopes(), np.nan if top is None else float(top),
           float(SLOPE_BLOCK * min(grid.cell_x, grid.cell_y)), float(tol), int(bisections), int(max_steps), xyz,
           status)
    return xyz, status
