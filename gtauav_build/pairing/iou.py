"""Exact IoU of convex quadrilaterals with axis-aligned boxes, vectorised.

The footprint of a pinhole camera on flat ground is a convex quadrilateral;
a tile is an axis-aligned box. For a simple polygon P and a box
B = [x0, x1] x [y0, y1], integrate edge by edge (a Green's theorem argument):

    area(P n B) = | sum over edges e of P of  -sgn(dx_e) * integral over x in e n [x0, x1]
                                                   of (clamp(y_e(x), y0, y1) - y0) dx |

At any x the edges above and below P's interior contribute clamp(hi) - y0 and
-(clamp(lo) - y0): together the length of [lo, hi] n [y0, y1]. The integral of
a clamped linear function has a closed form, so each pair costs a few dozen
flops over 4 edges, with no per-pair branching or vertex lists. Exact up to
floating point (checked against shapely and an exact rational reference in
the tests).

Both the shoelace area and the clamp integral work relative to each polygon's
first vertex: at UTM magnitudes (x ~ 6e5, y ~ 2.7e6 m) products of absolute
coordinates lose about 1e-8 of a footprint's area to cancellation, relative
ones about 1e-15.
"""

from __future__ import annotations

import numpy as np


def polygon_area(pts: np.ndarray) -> np.ndarray:
    """Signed shoelace area of (M, K, 2) polygons (positive counter-clockwise)."""
    pts = np.asarray(pts, np.float64)
    pts = pts - pts[:, :1]  # relative to the first vertex: no cancellation of large products
    nxt = np.roll(pts, -1, axis=1)
    return 0.5 * (pts[..., 0] * nxt[..., 1] - nxt[..., 0] * pts[..., 1]).sum(axis=1)


def _mean_clamped(a, b, y0, y1):
    """Mean of clamp(w, y0, y1) - y0 for w uniform between a and b (any order)."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    mid_lo, mid_hi = np.clip(lo, y0, y1), np.clip(hi, y0, y1)
    width = hi - lo
    # the part of [lo, hi] inside [y0, y1] contributes its mean height, the part above y1 the full height
    mid = np.maximum(mid_hi - mid_lo, 0.0)
    above = np.maximum(hi - np.maximum(lo, y1), 0.0)
    total = mid * ((mid_lo + mid_hi) / 2 - y0) + above * (y1 - y0)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = total / width
    point = np.clip((lo + hi) / 2, y0, y1) - y0
    return np.where(width > 1e-12 * (1 + np.abs(hi)), mean, point)


def quad_box_intersection_area(quads: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Areas of simple polygons (M, K, 2) (any orientation) intersected with boxes (M, 4) = minx, miny, maxx, maxy."""
    p = np.asarray(quads, np.float64)
    origin = p[:, 0]  # per-polygon origin: the integral then works with small numbers
    p = p - origin[:, None]
    boxes = np.asarray(boxes, np.float64) - np.tile(origin, 2)
    x0, y0, x1, y1 = (boxes[:, i : i + 1] for i in range(4))
    xa, ya = p[..., 0], p[..., 1]
    q = np.roll(p, -1, axis=1)
    xb, yb = q[..., 0], q[..., 1]
    left, right = np.minimum(xa, xb), np.maximum(xa, xb)
    xl, xr = np.maximum(left, x0), np.minimum(right, x1)
    span = xr - xl
    dx = xb - xa
    with np.errstate(divide="ignore", invalid="ignore"):  # vertical edges: masked out below
        slope = (yb - ya) / dx
        fl = np.where(dx != 0, ya + (xl - xa) * slope, ya)
        fr = np.where(dx != 0, ya + (xr - xa) * slope, yb)
    contrib = np.where(span > 0, span * _mean_clamped(fl, fr, y0, y1), 0.0)
    return np.abs((-np.sign(dx) * contrib).sum(axis=1))


def quad_box_iou(quads: np.ndarray, quad_areas: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Exact IoU of convex polygons with axis-aligned boxes, row by row.

    Args:
        quads: (M, K, 2) polygons.
        quad_areas: (M,) their areas.
        boxes: (M, 4) minx, miny, maxx, maxy.

    Returns:
        (M,) IoU.
    """
    inter = quad_box_intersection_area(quads, boxes)
    box_area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = quad_areas + box_area - inter
    return np.where(union > 0, inter / union, 0.0)
