"""Exact ray casting on a DEM/DSM grid: a walk down a pyramid of maximum heights, then each bilinear patch
solved in closed form (compiled, numba).

GridTerrain interpolates bilinearly between cell centres, so between four neighbouring centres the surface is
z = a + b fc + c fr + e fc fr, with fc, fr the fractions across the patch; along a ray fc and fr are linear in the
distance t, so the ray's height above the patch is a quadratic in t whose first root in the ray's stretch over
the patch is where it meets the ground, exactly. Patches the ray passes high above are skipped in groups: level
L of the pyramid holds the highest corner of each 8^L x 8^L patches, and a ray whose lowest point over such a
group is above it cannot meet any of them. A ray starts at the top and goes down a level only where it may meet
the ground, so a view over a town of 20 m cliffs costs what one over a meadow does (sphere tracing crawls beside
every cliff, its slope bound being the cliff's).

Coordinates: c, r are column and row in cell-centre units (0 at the first cell's centre), as GridTerrain.height
computes them. Patch square (kc, kr) spans c in [kc - 1, kc), r in [kr - 1, kr), for kc in 0..cols and kr in
0..rows: the outer half cells are the first and last squares, where the edge cells' heights hold.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .ray_status import FAR, HIT, LOST

# numba's cache notices only a change to this file: the files whose kernels and constants these kernels compile in,
# each with its digest (tests/test_layers.py keeps them true), so that a change there changes this file too and
# its cached kernels compile again instead of keeping the old code
KERNEL_SOURCES = {"ray_status.py": "4a3d24cecf066434"}

SHIFT = 3  # a pyramid node holds 2^SHIFT x 2^SHIFT nodes of the level below
BRANCH = 1 << SHIFT
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")  # IEEE division: no zero checks in the loop
# the walk and its patch test compiled into their callers: a call per ray and per patch, its arguments spilled,
# cost a view on a DSM about a tenth of its time
_inline = numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")


def max_pyramid(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pyramid of maximum heights of a grid of 2 x 2 cells or more, flattened for the kernel.

    Args:
        z: (rows, cols) heights; NaN where unknown (a patch touching one is never skipped, and meeting it ends
            the ray as off the DEM).

    Returns:
        (values, offsets, level rows, level columns): level L's node (i, j) is values[offsets[L] + i * cols[L] + j].
    """
    rows, cols = z.shape
    zz = np.where(np.isnan(z), np.inf, z)
    patch = np.maximum.reduce([zz[:-1, :-1], zz[:-1, 1:], zz[1:, :-1], zz[1:, 1:]])  # (rows - 1, cols - 1)
    level = patch[np.clip(np.arange(rows + 1) - 1, 0, rows - 2)][:, np.clip(np.arange(cols + 1) - 1, 0, cols - 2)]
    levels = [level]
    while level.shape[0] > 1 or level.shape[1] > 1:
        r, c = -(-level.shape[0] // BRANCH), -(-level.shape[1] // BRANCH)
        padded = np.full((r * BRANCH, c * BRANCH), -np.inf)
        padded[: level.shape[0], : level.shape[1]] = level
        level = padded.reshape(r, BRANCH, c, BRANCH).max(axis=(1, 3))
        levels.append(level)
    offsets = np.cumsum([0] + [lv.size for lv in levels[:-1]]).astype(np.int64)
    return (np.concatenate([lv.ravel() for lv in levels]), offsets, np.array([lv.shape[0] for lv in levels], np.int64),
            np.array([lv.shape[1] for lv in levels], np.int64))


@_jit
def _fraction(k, n, c0, dc, t):
    """The patch index along one axis of square k (of n cells) and the fraction across it at t: (index, value at
    t, rate per metre); 0 or 1, not moving, in the outer half cells."""
    j = min(max(k - 1, 0), n - 2)
    if k - 1 < 0:
        return j, 0.0, 0.0
    if k - 1 > n - 2:
        return j, 1.0, 0.0
    return j, c0 + t * dc - j, dc


@_inline
def _patch_hit(z, kc, kr, c0, r0, dc, dr, oz, dz, t, t_out):
    """Where the ray meets square (kc, kr)'s patch over [t, t_out]: (HIT, t_hit), (LOST, t) at a patch with a
    corner of no data, else (FAR, t_out) for no meeting here."""
    rows, cols = z.shape
    j, ac, bc = _fraction(kc, cols, c0, dc, t)
    i, ar, br = _fraction(kr, rows, r0, dr, t)
    z00, z01, z10, z11 = z[i, j], z[i, j + 1], z[i + 1, j], z[i + 1, j + 1]
    if math.isnan(z00) or math.isnan(z01) or math.isnan(z10) or math.isnan(z11):
        return LOST, t
    b, c, e = z01 - z00, z10 - z00, z00 - z01 - z10 + z11
    # the ray's height over the patch, s metres past t: q2 s^2 + q1 s + q0
    q0 = (oz + dz * t) - (z00 + b * ac + c * ar + e * ac * ar)
    if q0 <= 0:
        return HIT, t
    q1 = dz - b * bc - c * br - e * (ac * br + bc * ar)
    q2 = -e * bc * br
    span = t_out - t
    s = math.inf
    if q2 == 0.0:  # straight along the ray
        if q1 < 0:
            s = -q0 / q1
    else:
        disc = q1 * q1 - 4 * q2 * q0
        if disc >= 0:
            q = -0.5 * (q1 + math.copysign(math.sqrt(disc), q1))  # the stable pair of roots: q / q2 and q0 / q
            for root in (q / q2, q0 / q if q != 0 else math.inf):
                if 0 <= root < s:
                    s = root
    if s <= span:
        return HIT, t + s
    return FAR, t_out


@_jit
def _node_exit(k, shift, c0, inv):
    """Where (t) the ray leaves, along one axis, the pyramid node of 2^shift squares holding square k (``inv``:
    1 / the axis's rate, 0 when the ray does not move along it)."""
    if inv > 0:
        return ((((k >> shift) + 1) << shift) - 1 - c0) * inv
    if inv < 0:
        return (((k >> shift) << shift) - 1 - c0) * inv
    return math.inf


@_jit
def _square(c0, dc, t, n):
    """The square index along one axis just past t (clamped to the grid's 0..n)."""
    return min(max(int(math.floor(c0 + (t + 1e-9 * (1.0 + abs(t))) * dc)) + 1, 0), n)


@_jit
def _next_square(kc, kr, c0, r0, dc, dr, t, ec, er, shift, rows, cols, slack_c, slack_r):
    """The squares along each axis just past t, the walk's t_out from square (kc, kr) (ec, er: its exits along c
    and r): _square's, stepped by one along the axis crossed where that is certain, else computed by _square.
    Certain: at level 0, by one axis, _square's nudge past the boundary above ``slack_c`` (or ``slack_r``), far
    above the rounding of that axis's coordinate, and the other axis's coordinate that far from its own boundary
    (or not moving). Stepping takes _square's float chain off the walk's critical path."""
    eps = 1e-9 * (1.0 + abs(t))  # _square's nudge
    if shift == 0 and t == ec and abs(dc) * eps > slack_c and (dr == 0 or (er - t - eps) * abs(dr) > slack_r):
        return min(max(kc + (1 if dc > 0 else -1), 0), cols), kr
    if shift == 0 and t == er and abs(dr) * eps > slack_r and (dc == 0 or (ec - t - eps) * abs(dc) > slack_c):
        return kc, min(max(kr + (1 if dr > 0 else -1), 0), rows)
    return _square(c0, dc, t, cols), _square(r0, dr, t, rows)


@_inline
def first_hit(z, pyr, offsets, lrows, lcols, c0, r0, dc, dr, oz, dz, t, t_end, level):
    """The first meeting of a ray with the grid between t and t_end, walking the maximum pyramid from ``level``.

    Any starting level gives the same answer (a node the ray clears holds only squares it clears); the top is the
    usual start, a lower one saves the descent where the ray is known to be near the ground.

    Args:
        z: the heights.
        pyr, offsets, lrows, lcols: max_pyramid's.
        c0, r0, dc, dr: the ray's cell-centre coordinates at t = 0 and their rates per metre.
        oz, dz: its height at t = 0 and rate.
        t, t_end: where to look, metres along the ray (t_end within the grid's coverage).
        level: the pyramid level to start at (len(offsets) - 1: the top).

    Returns:
        (HIT, t_hit), (LOST, t) at a patch of no data, or (FAR, t_end) when it meets nothing before t_end (nor at
        it, where t starts there: the ground on the coverage's closed edge is ground).
    """
    rows, cols = z.shape
    top = len(offsets) - 1
    inv_c = 1.0 / dc if dc != 0 else 0.0
    inv_r = 1.0 / dr if dr != 0 else 0.0
    # far above the rounding of a coordinate on this grid (a few units in the last place of its size)
    slack_c, slack_r = 1e-12 * (1.0 + 2.0 * abs(c0) + 2.0 * cols), 1e-12 * (1.0 + 2.0 * abs(r0) + 2.0 * rows)
    kc, kr = _square(c0, dc, t, cols), _square(r0, dr, t, rows)
    if t >= t_end:  # no stretch left to walk (a ray down to the top just on the coverage's edge): met here or not
        state, th = _patch_hit(z, kc, kr, c0, r0, dc, dr, oz, dz, t, t)
        return (state, th) if state != FAR else (FAR, t_end)
    while t < t_end:
        shift = SHIFT * level
        ec, er = _node_exit(kc, shift, c0, inv_c), _node_exit(kr, shift, r0, inv_r)
        t_out = min(t_end, ec, er)
        t_out = max(t_out, t + 1e-9 * (1.0 + abs(t)))
        clear = oz + dz * (t_out if dz < 0 else t) > pyr[offsets[level] + (kr >> shift) * lcols[level] + (kc >> shift)]
        if not clear and level > 0:
            level -= 1
            continue
        if not clear:
            state, th = _patch_hit(z, kc, kr, c0, r0, dc, dr, oz, dz, t, t_out)
            if state != FAR:
                return state, th
        # past this node; look a level wider where the next node has another parent, or where a rising ray is
        # already above the parent's highest point (the walk is the same from any level: it climbs back out of the
        # canopy it starts in instead of crossing each of the parent's nodes)
        t = t_out
        nc, nr = _next_square(kc, kr, c0, r0, dc, dr, t, ec, er, shift, rows, cols, slack_c, slack_r)
        up = shift + SHIFT
        if level < top and ((nc >> up) != (kc >> up) or (nr >> up) != (kr >> up)):
            level += 1
        elif dz > 0 and level < top and oz + dz * t > pyr[offsets[level + 1] + (nr >> up) * lcols[level + 1]
                                                          + (nc >> up)]:
            level += 1
        kc, kr = nc, nr
    return FAR, t_end


@_jit
def domain_exit(rows, cols, c0, r0, dc, dr):
    """Where a ray leaves the grid's coverage, c in [-0.5, cols - 0.5] and r in [-0.5, rows - 0.5].

    Args:
        rows, cols: the grid's size.
        c0, r0, dc, dr: the ray's cell-centre coordinates at t = 0 and their rates per metre.

    Returns:
        t, metres along the ray (inf for a vertical ray).
    """
    t = math.inf
    if dc > 0:
        t = min(t, (cols - 0.5 - c0) / dc)
    elif dc < 0:
        t = min(t, (-0.5 - c0) / dc)
    if dr > 0:
        t = min(t, (rows - 0.5 - r0) / dr)
    elif dr < 0:
        t = min(t, (-0.5 - r0) / dr)
    return t


@_jit
def square_entry(c0, r0, dc, dr, t, rows, cols):
    """Where the ray entered the square it is in just past t: the later of its two axes' crossings, each computed
    as _node_exit computes the previous square's exit (so a walk started there meets that square's patch with the
    very t a walk arriving from behind would).

    Args:
        c0, r0, dc, dr: the ray's cell-centre coordinates at t = 0 and their rates per metre.
        t: metres along the ray.
        rows, cols: the grid's size.

    Returns:
        t of the entry, metres (-inf for a vertical ray in the square it starts in).
    """
    kc, kr = _square(c0, dc, t, cols), _square(r0, dr, t, rows)
    inv_c = 1.0 / dc if dc != 0 else 0.0
    inv_r = 1.0 / dr if dr != 0 else 0.0
    ec = (kc - 1 - c0) * inv_c if dc > 0 else ((kc - c0) * inv_c if dc < 0 else -math.inf)
    er = (kr - 1 - r0) * inv_r if dr > 0 else ((kr - r0) * inv_r if dr < 0 else -math.inf)
    return max(ec, er)


@_jit
def range_max(pyr, offsets, lrows, lcols, c_lo, c_hi, r_lo, r_hi, rows, cols, most):
    """An upper bound of the grid over a box: the highest patch corner of the pyramid nodes holding every square
    that meets it, at the lowest level where the box spans at most ``most`` nodes.

    Args:
        pyr, offsets, lrows, lcols: max_pyramid's.
        c_lo, c_hi, r_lo, r_hi: the box in cell-centre coordinates (clamped to the grid).
        rows, cols: the grid's size.
        most: the most nodes to read.

    Returns:
        The height (inf where a patch has no data).
    """
    k0, k1 = _clamped(c_lo, cols), _clamped(c_hi, cols)
    j0, j1 = _clamped(r_lo, rows), _clamped(r_hi, rows)
    level = 0
    while level < len(offsets) - 1 and (((k1 >> (SHIFT * level)) - (k0 >> (SHIFT * level)) + 1)
                                        * ((j1 >> (SHIFT * level)) - (j0 >> (SHIFT * level)) + 1)) > most:
        level += 1
    s, base, width = SHIFT * level, offsets[level], lcols[level]
    out = -math.inf
    for i in range(j0 >> s, (j1 >> s) + 1):
        for j in range(k0 >> s, (k1 >> s) + 1):
            out = max(out, pyr[base + i * width + j])
    return out


@_jit
def _clamped(c, n):
    """The square index (0..n) holding coordinate c, clamped to the grid."""
    return min(max(int(math.floor(min(max(c, -2.0), n + 1.0))) + 1, 0), n)
