"""Ground footprints: where the rays through the image corners meet z = 0, or the rays through points
along the image's edges meet a terrain (a polygon, geo/terrain.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from .camera import Intrinsics, image_corners, pixel_rays, rotation
from .terrain import cast_rays

# a ray that descends less steeply than this never meets the ground in practice
MIN_DESCENT = 1e-9


@dataclass
class Footprints:
    """Vectorised result for N poses.

    corners: (N, 4, 2) ground points of the image corners TL, TR, BR, BL (metres);
    ok: (N,) bool; reason: (N,) object, None where ok.
    """

    corners: np.ndarray
    ok: np.ndarray
    reason: np.ndarray

    @property
    def ring(self) -> np.ndarray:
        """The footprint polygons' vertices (N, K, 2): the 4 corners on flat ground."""
        return self.corners

    @property
    def location(self) -> np.ndarray:
        """Mean of the 4 corners (GTA-UAV's drone_loc_x_y), (N, 2)."""
        return self.corners.mean(axis=1)


def project_pixels(cam_xyz, rot, fx, fy, cx, cy, u, v):
    """Where pixels' rays meet flat ground (z = 0).

    Args:
        cam_xyz: (N, 3) camera positions, metres (z the altitude above the ground).
        rot: (N, 3, 3) camera -> world rotations (camera.rotation).
        fx, fy, cx, cy: (N,) intrinsics in pixels.
        u, v: (N, K) pixel coordinates.

    Returns:
        (ground points (N, K, 2), ray descent (N, K)); a descent >= 0 means the ray never falls to the ground.
    """
    rays = pixel_rays(u, v, fx[:, None], fy[:, None], cx[:, None], cy[:, None])  # (N, K, 3)
    world = np.einsum("nij,nkj->nki", rot, rays)
    dz = world[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -cam_xyz[:, None, 2] / dz
    ground = cam_xyz[:, None, :2] + t[..., None] * world[..., :2]
    return ground, dz


def footprints(x, y, alt, roll, pitch, yaw, lens: Intrinsics, max_range: float) -> Footprints:
    """Ground footprints (the 4 image corners projected to flat ground) of N poses.

    Args:
        x, y, alt: (N,) camera position in metres (alt above the ground).
        roll, pitch, yaw: (N,) attitude in degrees (docs/conventions.md).
        lens: the geo.camera.Intrinsics (fx, fy, cx, cy, width, height in pixels; each (N,) or a scalar).
        max_range: metres; a corner landing farther from the camera (horizontally) refuses the pose.

    Returns:
        Footprints: corners (N, 4, 2) in tl, tr, br, bl order, ok (N,) and the reason of each refused pose.
    """
    fx, fy, cx, cy, width, height = lens
    x, y, alt = (np.asarray(a, np.float64) for a in (x, y, alt))
    fx, fy, cx, cy = (np.asarray(a, np.float64) * np.ones_like(x) for a in (fx, fy, cx, cy))
    rot = rotation(roll, pitch, yaw)
    u, v = image_corners(width * np.ones_like(x), height * np.ones_like(x))
    cam = np.stack([x, y, alt], -1)
    ground, dz = project_pixels(cam, rot, fx, fy, cx, cy, u, v)
    reason = np.full(len(x), None, dtype=object)
    misses = ~(dz < -MIN_DESCENT).all(axis=1)
    reason[misses] = "a corner ray points at or above the horizon (pitch too high for the field of view)"
    dist = np.hypot(ground[..., 0] - x[:, None], ground[..., 1] - y[:, None])
    far = ~misses & (dist.max(axis=1) > max_range)
    for i in np.flatnonzero(far):
        reason[i] = f"a corner lands {dist[i].max():.0f} m from the camera, beyond --max-range {max_range:g} m"
    ok = ~(misses | far)
    ground[~ok] = np.nan
    return Footprints(ground, ok, reason)


EDGE_SAMPLES = 8  # points per image edge on terrain (corners included): a 32-gon outline


def outline_pixels(width, height, per_edge: int = EDGE_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-edge points along the image's boundary in ring order.

    Args:
        width, height: (N,) image sizes.
        per_edge: points per edge, starting at its first corner.

    Returns:
        (u, v), each (N, 4 * per_edge): the top edge left to right, then the right, bottom and left edges;
        points 0, per_edge, 2 per_edge and 3 per_edge are the corners TL, TR, BR, BL.
    """
    w = np.asarray(width, np.float64)[..., None]
    h = np.asarray(height, np.float64)[..., None]
    s = np.arange(per_edge) / per_edge
    one, zero = np.ones_like(s), np.zeros_like(s)
    u = np.concatenate([s * w, one * w, (1 - s) * w, zero * w], -1)
    v = np.concatenate([zero * h, s * h, one * h, (1 - s) * h], -1)
    return u, v


@dataclass
class TerrainFootprints(Footprints):
    """Footprints on a terrain: ``outline`` (N, 4 * per_edge, 2) is the polygon, ``corners`` its 4 corners."""

    outline: np.ndarray = None
    cam_z: np.ndarray = None  # camera heights in the terrain's datum
    ground_z: np.ndarray = None  # the terrain under each camera

    @property
    def ring(self) -> np.ndarray:
        """The outline."""
        return self.outline


def terrain_footprints(x, y, cam_z, roll, pitch, yaw, lens: Intrinsics, terrain, max_range: float,
                       per_edge: int = EDGE_SAMPLES) -> TerrainFootprints:
    """Footprints where the rays through points along each image edge meet a terrain.

    Args:
        x, y: (N,) camera positions, metres.
        cam_z: (N,) camera heights in the terrain's datum (terrain.camera_heights).
        roll, pitch, yaw: (N,) attitude, degrees.
        lens: the geo.camera.Intrinsics (each field (N,) or a scalar).
        terrain: the geo.terrain.Terrain.
        max_range: metres; a boundary ray meeting the ground farther from the camera refuses the pose.
        per_edge: boundary points per edge, corners included.

    Returns:
        TerrainFootprints: outline (N, K, 2), corners (N, 4, 2), ok and the reason of each refused pose (the
        first of its rays' reasons).
    """
    fx, fy, cx, cy, width, height = lens
    x, y, cam_z = (np.asarray(a, np.float64) for a in (x, y, cam_z))
    n = len(x)
    fx, fy, cx, cy = (np.asarray(a, np.float64) * np.ones_like(x) for a in (fx, fy, cx, cy))
    u, v = outline_pixels(width * np.ones_like(x), height * np.ones_like(x), per_edge)
    rays = np.einsum("nij,nkj->nki", rotation(roll, pitch, yaw),
                     pixel_rays(u, v, fx[:, None], fy[:, None], cx[:, None], cy[:, None]))
    k = rays.shape[1]
    origins = np.repeat(np.stack([x, y, cam_z], -1), k, axis=0)
    hits = cast_rays(origins, rays.reshape(-1, 3), terrain, max_range)
    outline = hits.xy.reshape(n, k, 2)
    why = hits.reason.reshape(n, k)
    reason = np.array([next((r for r in row if r is not None), None) for row in why], dtype=object)
    ok = reason == None  # noqa: E711
    outline[~ok] = np.nan
    return TerrainFootprints(outline[:, ::per_edge].copy(), ok, reason, outline=outline)


CORNER_NAMES = ("tl", "tr", "br", "bl")  # image corners in ring order, as queries.parquet names them


def corner_polygons(corners: np.ndarray):
    """(N, 4, 2) corners -> N shapely polygons."""
    return shapely.polygons(np.concatenate([corners, corners[:, :1]], axis=1))


def corners_from_columns(cols) -> np.ndarray:
    """(N, 4, 2) corners from a table's (or dict's) corner_{tl,tr,br,bl}_{x,y} columns."""
    def column(name):
        c = cols[name]
        return np.asarray(c.to_numpy() if hasattr(c, "to_numpy") else c, dtype=np.float64)

    return np.stack([np.stack([column(f"corner_{c}_x"), column(f"corner_{c}_y")], -1) for c in CORNER_NAMES], 1)

