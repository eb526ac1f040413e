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

Attitude from the match: G^-1 (ground -> image) is K [r1 r2 t] up to scale,
with r1, r2 the first two columns of the world -> camera rotation and t its
translation; with the intrinsics K known, K^-1 G^-1 gives the rotation (made
orthonormal) and the camera's position and height, and so the heading, roll
and pitch in docs/conventions.md's angles (R = Rz(-yaw) Ry(roll) Rx(pitch) R0,
a Z-Y-X Euler decomposition of R R0^T). Without intrinsics only the heading is
known: the ground direction of the image's upward axis at its centre.

A match is refused (never a confident wrong position) unless the mapped
image outline is a convex quadrilateral in front of the camera, with the
orientation every view from above has (no mirror), and its ground area lies
within ``scale_tolerance`` of the footprint area the pose's altitude and
field of view predict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geo.camera import R0, rotation

HEADING_TOLERANCE = 30.0  # degrees between the matched heading and the pose's yaw before it is flagged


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
    """Where the point straight below the camera appears in its image.

    Args:
        roll, pitch, yaw: the attitude, degrees.
        fx, fy, cx, cy: intrinsics in pixels.

    Returns:
        Pixel-edge coordinates (u, v); None when the nadir is not in front of the camera.
    """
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
    alt: float = math.nan  # height above the ground, m (NaN when unknown)

    def corners(self) -> np.ndarray:
        """The image corners in pixel-edge coordinates (top-left, top-right, bottom-right, bottom-left)."""
        w, h = self.width, self.height
        return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])


    @classmethod
    def from_row(cls, row: dict) -> "QueryCamera":
        """From a queries.parquet row (columns it lacks or leaves null: NaN, image size 0 = unknown)."""
        def num(name):
            v = row.get(name)
            return math.nan if v is None else float(v)

        size = {k: int(row[k]) if row.get(k) is not None and math.isfinite(row[k]) else 0 for k in ("width", "height")}
        return cls(**size, **{k: num(k) for k in ("fx", "fy", "cx", "cy", "roll", "pitch", "yaw", "footprint_area",
                                                  "alt")})

    def ground_pixel(self) -> float | None:
        """Metres on the ground per pixel of the camera model at the image centre (the geometric mean
        of the two directions): from the altitude, focal length and pitch, else from the footprint area;
        None when neither is known."""
        if np.isfinite([self.alt, self.fx, self.fy, self.pitch]).all() and self.alt > 0 and -170 < self.pitch < -10:
            s = math.sin(math.radians(-self.pitch))
            return self.alt / s / math.sqrt(self.fx * self.fy * s)  # slant range / focal; along-track 1/s longer
        if np.isfinite(self.footprint_area) and self.footprint_area > 0 and self.width > 0 and self.height > 0:
            return math.sqrt(self.footprint_area / (self.width * self.height))
        return None

    def intrinsics(self) -> np.ndarray | None:
        """K (pixel-edge coordinates), or None when the dataset does not record it."""
        if not np.isfinite([self.fx, self.fy, self.cx, self.cy]).all():
            return None
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass
class Attitude:
    """What a match says of the camera: its heading, and with intrinsics its roll, pitch and position (x, y,
    height above the ground plane; with PnP on a DEM, above the DEM under it, and z in the DEM's datum)."""

    heading: float  # degrees clockwise from grid north, in [0, 360)
    roll: float | None = None
    pitch: float | None = None
    position: np.ndarray | None = None  # (3,) metres: x, y and the height above the ground under the camera
    z: float | None = None  # the camera's height in the DEM's datum (localize --dem's PnP)


def angles_of(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees of a camera -> world rotation (geo/camera.py's convention; yaw in [0, 360))."""
    q = r @ R0.T  # = Rz(-yaw) Ry(roll) Rx(pitch)
    roll = math.degrees(math.asin(float(np.clip(-q[2, 0], -1.0, 1.0))))
    pitch = math.degrees(math.atan2(q[2, 1], q[2, 2]))
    yaw = (-math.degrees(math.atan2(q[1, 0], q[0, 0]))) % 360.0
    return roll, pitch, yaw


def attitude_from(g: np.ndarray, cam: QueryCamera) -> Attitude | None:
    """The camera attitude an image-to-ground map ``g`` (pixel-edge coordinates -> metres) implies;
    None when the map is degenerate."""
    k = cam.intrinsics()
    if k is None:
        c = np.array([[cam.width / 2, cam.height / 2], [cam.width / 2, cam.height / 4]])
        (p, q), w = apply(g, c)
        if not np.isfinite([*p, *q]).all() or np.sign(w[0]) != np.sign(w[1]):
            return None
        return Attitude(math.degrees(math.atan2(q[0] - p[0], q[1] - p[1])) % 360.0)
    centre = apply(g, np.array([[cam.width / 2, cam.height / 2]]))[0][0]
    if not np.isfinite(centre).all():
        return None
    # ground coordinates relative to the view's centre: at UTM magnitudes K^-1 G^-1 loses the position
    shift = np.array([[1.0, 0.0, -centre[0]], [0.0, 1.0, -centre[1]], [0.0, 0.0, 1.0]])
    try:
        m = np.linalg.inv(k) @ np.linalg.inv(shift @ g)
    except np.linalg.LinAlgError:
        return None
    lam = 2.0 / (np.linalg.norm(m[:, 0]) + np.linalg.norm(m[:, 1]))
    if m[2, 2] < 0:  # the ground (the view's centre, at the new origin) must lie in front of the camera
        lam = -lam
    a, b = lam * m[:, 0], lam * m[:, 1]
    u, _, vt = np.linalg.svd(np.c_[a, b, np.cross(a, b)])
    rt = u @ vt  # world -> camera, the nearest rotation
    if np.linalg.det(rt) < 0:
        return None
    r = rt.T
    position = -r @ (lam * m[:, 2]) + np.array([centre[0], centre[1], 0.0])
    roll, pitch, yaw = angles_of(r)
    return Attitude(yaw, roll, pitch, position)


def heading_gap(heading, yaw):
    """|heading - yaw| in degrees, wrapped to [0, 180] (NaN in, NaN out; arrays too)."""
    return np.abs((np.asarray(heading, np.float64) - yaw + 180.0) % 360.0 - 180.0)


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
    """The query's point on the ground through its match with a tile.

    Args:
        h: the 3 x 3 drone -> tile pixel transform.
        tile_bounds: the tile's ground bounds.
        tile_shape: the tile image's (h, w).
        drone_shape: the drone image's (h, w).
        cam: the query's camera (intrinsics, attitude, footprint area).
        where: 'footprint' (its centre) or 'camera' (the point below it).
        scale_tolerance: refuse a match whose ground area differs from the footprint's by more than this factor.

    Returns:
        Estimate: the ground position, heading, and the reason when refused.
    """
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
        # the vertical does not turn with the heading: a photo whose heading is unknown has its point below it too
        p = nadir_pixel(cam.roll, cam.pitch, cam.yaw if np.isfinite(cam.yaw) else 0.0, cam.fx, cam.fy, cam.cx, cam.cy)
        if p is None:
            return Estimate(None, g, "the point under the camera is not in front of it (pitch at or above 0)")
        pt, pw = apply(g, p[None])
        if not np.sign(pw[0]) == np.sign(w[0]):
            return Estimate(None, g, "the point under the camera maps beyond the horizon")
        xy = pt[0]
    return Estimate(np.asarray(xy, np.float64), g)
