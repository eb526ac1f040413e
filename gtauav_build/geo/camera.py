"""The camera model (docs/conventions.md), vectorised over poses.

World: x east, y north, z up, metres; flat ground at z = 0. Camera frame as
in OpenCV: x right (image u), y down (image v), z forward (optical axis).
Angles in degrees, as a DJI gimbal reports them:
- yaw: heading of the forward direction, clockwise from grid north;
- pitch: optical axis above the horizon (0 level, -90 nadir, -100 past nadir);
- roll: about the horizontal heading axis, positive = right side down,
  applied after the pitch.

    R (camera -> world) = Rz(-yaw) . Ry(roll) . Rx(pitch) . R0

with R0 the camera looking north, level, image right = east; Rx, Ry, Rz the
right-handed rotations about east, north and up.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# camera axes (right, down, forward) -> world (east, down = -up, north)
R0 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rotation(roll, pitch, yaw) -> np.ndarray:
    """Camera -> world rotation matrices from angles in degrees (docs/conventions.md).

    Args:
        roll, pitch, yaw: arrays (N,) or scalars, degrees; pitch -90 looks straight down, yaw is clockwise from north.

    Returns:
        (N, 3, 3) rotations taking camera-frame vectors (x right, y down, z forward) to world (east, north, up).
    """
    r, p, y = (np.radians(np.asarray(v, dtype=np.float64)) for v in (roll, pitch, yaw))
    return _rz(-y) @ _ry(r) @ _rx(p) @ R0


class Intrinsics(NamedTuple):
    """Pinhole intrinsics of N images in pixels: each field (N,) or a scalar shared by all."""

    fx: object
    fy: object
    cx: object
    cy: object
    width: object
    height: object


def intrinsics_from_fov(hfov, vfov, width, height):
    """Pinhole intrinsics whose field of view spans the image edges (pixel edges 0 and W).

    Args:
        hfov, vfov: horizontal and vertical field of view, degrees.
        width, height: image size, pixels.

    Returns:
        (fx, fy, cx, cy) in pixels, arrays broadcast from the inputs.
    """
    width = np.asarray(width, dtype=np.float64)
    height = np.asarray(height, dtype=np.float64)
    fx = (width / 2) / np.tan(np.radians(np.asarray(hfov, dtype=np.float64)) / 2)
    fy = (height / 2) / np.tan(np.radians(np.asarray(vfov, dtype=np.float64)) / 2)
    return fx, fy, width / 2, height / 2


def resolve_intrinsics(fx, fy, cx, cy, hfov, vfov, width, height, out_width=None, out_height=None):
    """The one intrinsics rule pair, render and the importers share (vectorised).

    Args:
        fx, fy, cx, cy: given intrinsics in pixels of a width x height image; NaN fx where not given.
        hfov, vfov: fields of view in degrees, used where fx is NaN.
        width, height: the image size the intrinsics refer to.
        out_width, out_height: the size to express them for (default: width x height); given ones scale with it.

    Returns:
        (fx, fy, cx, cy) in pixels of an out_width x out_height image.
    """
    fx, fy, cx, cy, width, height = (np.asarray(a, np.float64) for a in (fx, fy, cx, cy, width, height))
    ow = width if out_width is None else np.asarray(out_width, np.float64)
    oh = height if out_height is None else np.asarray(out_height, np.float64)
    sx, sy = ow / width, oh / height
    ffx, ffy, fcx, fcy = intrinsics_from_fov(hfov, vfov, ow, oh)
    given = np.isfinite(fx)
    return (np.where(given, fx * sx, ffx), np.where(given, fy * sy, ffy),
            np.where(given, cx * sx, fcx), np.where(given, cy * sy, fcy))


def pixel_rays(u, v, fx, fy, cx, cy) -> np.ndarray:
    """Camera-frame rays through pixel coordinates.

    Args:
        u, v: pixel coordinates (...), u to the right, v down, pixel edges at integers.
        fx, fy, cx, cy: intrinsics in pixels, broadcastable to u.

    Returns:
        (..., 3) unnormalised rays (x right, y down, z forward).
    """
    u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)


def image_corners(width, height) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-edge corners (N, 4): top-left, top-right, bottom-right, bottom-left."""
    w = np.asarray(width, np.float64)[..., None]
    h = np.asarray(height, np.float64)[..., None]
    u = np.concatenate([0 * w, w, w, 0 * w], -1)
    v = np.concatenate([0 * h, 0 * h, h, h], -1)
    return u, v
