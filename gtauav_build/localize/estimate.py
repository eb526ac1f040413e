"""From a drone-to-tile match to a ground position, or a refusal.

Flat ground makes the drone-image -> ground map a plane homography G. A
match gives H (drone pixels -> tile pixels); the tile's bounds give the affine
A (tile pixels -> ground metres), so G = A . H . S with S taking the camera
model's pixel-edge coordinates (docs/conventions.md: the field of view spans
the image edges 0..W) to OpenCV's pixel-centre coordinates of the file.

The query's reference point is mapped through G:
- footprint: the mean of the four image corners' ground points (as
  queries.loc_x/loc_y and GTA-UAV's drone_loc_x_y);
- camera: the image point of the downward vertical, from the pose's roll,
  pitch and yaw (the attitude an IMU gives; GPS is what is missing).

A match is refused (never a confident wrong position) unless the mapped
image outline is a convex quadrilateral in front of the camera, with the
orientation every view from above has (no mirror), and its ground area lies
within ``scale_tolerance`` of the footprint area the pose's altitude and
field of view predict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geo.camera import rotation


def tile_to_ground(bounds, shape) -> np.ndarray:
    """3 x 3 affine: OpenCV pixel coordinates of a tile image of ``shape`` (h, w) -> ground metres."""
    minx, miny, maxx, maxy = bounds
    h, w = shape
    sx, sy = (maxx - minx) / w, (maxy - miny) / h
    return np.array([[sx, 0.0, minx + 0.5 * sx], [0.0, -sy, maxy - 0.5 * sy], [0.0, 0.0, 1.0]])


def edges_to_file(model_size, file_shape) -> np.ndarray:
    """3 x 3: camera-model pixel-edge coordinates (image ``model_size`` (w, h)) -> OpenCV coordinates of
    the file (``file_shape`` (h, w)); the file may be a resized copy of the image the intrinsics describe."""
    w, h = model_size
    fh, fw = file_shape
    kx, ky = fw / w, fh / h
    return np.array([[kx, 0.0, -0.5], [0.0, ky, -0.5], [0.0, 0.0, 1.0]])


def apply(m: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 2) through the 3 x 3 ``m``: (N, 2) results and their homogeneous scale (N,)."""
    p = np.c_[pts, np.ones(len(pts))] @ m.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:], p[:, 2]


def nadir_pixel(roll, pitch, yaw, fx, fy, cx, cy) -> np.ndarray | None:
    """Pixel-edge coordinates of the point straight below the camera; None when it is not in front."""
    r = rotation([roll], [pitch], [yaw])[0]
    d = r.T @ np.array([0.0, 0.0, -1.0])  # world down, in camera axes
    if d[2] <= 1e-9:
        return None
    return np.array([fx * d[0] / d[2] + cx, fy * d[1] / d[2] + cy])


@dataclass
class QueryCamera:
    """What localization knows of a query besides its image: size, intrinsics, attitude."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    roll: float
    pitch: float
    yaw: float
    footprint_area: float  # m^2 the pose predicts (NaN when unknown)

    def corners(self) -> np.ndarray:
        """The image corners in pixel-edge coordinates (top-left, top-right, bottom-right, bottom-left)."""
        w, h = self.width, self.height
        return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])


@dataclass
class Estimate:
    """A position on the ground and the image-to-ground transform, or the reason there is none."""
    xy: np.ndarray | None  # (2,) ground metres
    image_to_ground: np.ndarray | None  # 3 x 3, pixel-edge coordinates -> metres
    reason: str | None = None


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _cross_z(ring: np.ndarray) -> np.ndarray:
    a = np.roll(ring, -1, axis=0) - ring
    b = np.roll(ring, -2, axis=0) - np.roll(ring, -1, axis=0)
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def locate(h: np.ndarray, tile_bounds, tile_shape, drone_shape, cam: QueryCamera, where: str,
           scale_tolerance: float) -> Estimate:
    """The query's ``where`` point ('footprint' or 'camera') on the ground through the tile match ``h``."""
    g = tile_to_ground(tile_bounds, tile_shape) @ h @ edges_to_file((cam.width, cam.height), drone_shape)
    ring, w = apply(g, cam.corners())
    if not (np.all(w > 0) or np.all(w < 0)) or not np.isfinite(ring).all():
        return Estimate(None, None, "the fitted transform puts part of the view beyond the horizon")
    turns = _cross_z(ring)
    # a view from above keeps the image's clockwise corner order (tl, tr, br, bl) on the x-east, y-north ground
    if not np.all(turns < 0):
        return Estimate(None, None, "the fitted transform folds or mirrors the view (not a camera looking down)")
    area = -_signed_area(ring)
    if np.isfinite(cam.footprint_area) and cam.footprint_area > 0:
        k = area / cam.footprint_area
        if not 1 / scale_tolerance <= k <= scale_tolerance:
            return Estimate(None, None, f"the matched view covers {k:.2f}x the footprint area the pose's "
                            f"altitude predicts (outside 1/{scale_tolerance:g}..{scale_tolerance:g})")
    if where == "footprint":
        xy = ring.mean(axis=0)
    else:
        p = nadir_pixel(cam.roll, cam.pitch, cam.yaw, cam.fx, cam.fy, cam.cx, cam.cy)
        if p is None:
            return Estimate(None, g, "the point under the camera is not in front of it (pitch at or above 0)")
        pt, pw = apply(g, p[None])
        if not np.sign(pw[0]) == np.sign(w[0]):
            return Estimate(None, g, "the point under the camera maps beyond the horizon")
        xy = pt[0]
    return Estimate(np.asarray(xy, np.float64), g)
