"""The camera's 3D pose from a drone-to-tile match on relief (`localize --dem`): OpenCV's solvePnPRansac.

A homography is exact only for flat ground. On a DEM (or a DSM) each matched tile pixel is lifted to the ground
point it shows, (x, y) from the tile's bounds and z from the terrain there, and the camera's pose is the one
whose projection of those points best meets their drone pixels: RANSAC over EPnP, then Levenberg-Marquardt on
the inliers. The intrinsics K are the camera model's (pixel-edge coordinates, docs/conventions.md), so the drone
pixels go from OpenCV's pixel-centre coordinates of the file to the model's first. The ground points are taken
relative to their mean: at UTM magnitudes PnP's arithmetic would otherwise lose centimetres.

OpenCV's pose maps world to camera, X_cam = R X + t, with the camera axes of geo/camera.py (x right, y down,
z forward): the camera -> world rotation of geo/camera.rotation is R^T, and the camera sits at -R^T t.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..cluster.cache import shared
from ..geo.camera import image_corners, pixel_rays, rotation
from ..geo.terrain import Terrain, cast_rays, open_dem
from .estimate import Attitude, angles_of, apply, edges_to_file, tile_to_ground

MIN_POINTS = 6  # ground points with heights a PnP fit needs (EPnP's minimal set is 4; 6 leaves a check)
PNP_ITERATIONS = 2000


@dataclass
class CameraPose:
    """A camera's position (x, y, z in the terrain's datum, metres) and camera -> world rotation, or why none."""

    position: np.ndarray | None
    rotation: np.ndarray | None
    inliers: int = 0
    reason: str | None = None


def solve_pose(src: np.ndarray, dst: np.ndarray, tile_bounds, tile_shape, photo_shape, k: np.ndarray,
               model_size, terrain: Terrain, reproj_px: float, min_inliers: int,
               guess: Attitude | None = None) -> CameraPose:
    """The camera pose that matched pixels imply, with the tile's pixels lifted onto the terrain.

    Args:
        src: (N, 2) drone pixels, OpenCV coordinates of the photo file.
        dst: (N, 2) the tile pixels they match.
        tile_bounds: the tile's ground bounds.
        tile_shape: the tile image's (h, w).
        photo_shape: the photo file's (h, w).
        k: 3 x 3 intrinsics of the camera model (pixel-edge coordinates of an image of ``model_size``).
        model_size: (w, h) of the image the intrinsics describe.
        terrain: the ground (a DEM or DSM in the dataset's CRS).
        reproj_px: RANSAC's inlier threshold, in model pixels.
        min_inliers: fewer inliers refuse the pose.
        guess: the homography's attitude and position (height above its ground plane): a second start, refined
            on the points it projects within ``reproj_px``; of the two solutions the one with more inliers wins
            (RANSAC over EPnP is unsteady on small near-nadir views of nearly flat ground).

    Returns:
        The CameraPose.
    """
    ground, _ = apply(tile_to_ground(tile_bounds, tile_shape), np.asarray(dst, np.float64))
    z = terrain.height(ground[:, 0], ground[:, 1])
    pixels, _ = apply(np.linalg.inv(edges_to_file(model_size, photo_shape)), np.asarray(src, np.float64))
    keep = np.isfinite(z) & np.isfinite(pixels).all(1)
    if keep.sum() < max(MIN_POINTS, min_inliers):
        return CameraPose(None, None, 0, f"{int(keep.sum())} matched points on the DEM, fewer than "
                          f"{max(MIN_POINTS, min_inliers)}")
    world = np.c_[ground[keep], z[keep]]
    origin = world.mean(axis=0)
    obj, img = (world - origin).astype(np.float64), pixels[keep].astype(np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, k, None, iterationsCount=PNP_ITERATIONS,
                                             reprojectionError=reproj_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    candidates = []
    if ok and inl is not None and len(inl) >= min_inliers:
        candidates.append(_refined(obj, img, k, rvec, tvec, inl.ravel(), reproj_px))
    if guess is not None and guess.position is not None and guess.roll is not None:
        r_cw = rotation([guess.roll], [guess.pitch], [guess.heading])[0]
        start = np.array([guess.position[0], guess.position[1], origin[2] + guess.position[2]]) - origin
        rv, tv = cv2.Rodrigues(r_cw.T)[0], (-r_cw.T @ start).reshape(3, 1)
        near = np.flatnonzero(_errors(obj, img, k, rv, tv) <= reproj_px)
        if len(near) >= MIN_POINTS:
            candidates.append(_refined(obj, img, k, rv, tv, near, reproj_px))
    best = max(candidates, key=lambda c: (len(c[2]), -c[3]), default=None)
    n = 0 if best is None else len(best[2])
    if best is None or n < min_inliers:
        return CameraPose(None, None, n, f"PnP: {n} inliers of {len(obj)}, fewer than --min-inliers {min_inliers}")
    rvec, tvec, inl, _ = best
    r_wc = cv2.Rodrigues(rvec)[0]
    position = -r_wc.T @ tvec.ravel() + origin
    if np.mean((obj[inl] @ r_wc.T + tvec.ravel())[:, 2] > 0) < 0.5:
        return CameraPose(None, None, n, "PnP: the matched ground points lie behind the solved camera")
    if not position[2] > terrain.height(position[0], position[1]):  # NaN (off the DEM) passes
        return CameraPose(None, None, n, "PnP: the solved camera is below the ground")
    return CameraPose(position, r_wc.T, n)


def _errors(obj, img, k, rvec, tvec) -> np.ndarray:
    """Each point's reprojection error, model pixels."""
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k, None)
    return np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)


def _refined(obj, img, k, rvec, tvec, inl, reproj_px):
    """Levenberg-Marquardt on the inliers from (rvec, tvec), then the inliers again: (rvec, tvec, inliers,
    their median error)."""
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], k, None, rvec.copy(), tvec.copy())
    err = _errors(obj, img, k, rvec, tvec)
    keep = np.flatnonzero(err <= reproj_px)
    return rvec, tvec, keep, float(np.median(err[keep])) if len(keep) else np.inf


def footprint_centre(pose: CameraPose, k: np.ndarray, model_size, terrain: Terrain,
                     max_range: float = 1e5) -> np.ndarray | None:
    """The mean of the four image corners' ground points on the terrain (queries.loc_x, loc_y on a DEM), seen
    from ``pose``; None when a corner's ray misses the ground.

    Args:
        pose: a solved CameraPose.
        k: the intrinsics (pixel-edge coordinates of ``model_size``).
        model_size: (w, h).
        terrain: the ground.
        max_range: metres; a corner farther away counts as a miss.

    Returns:
        (2,) metres, or None.
    """
    u, v = image_corners(model_size[0], model_size[1])
    rays = pixel_rays(u, v, k[0, 0], k[1, 1], k[0, 2], k[1, 2]) @ pose.rotation.T
    hits = cast_rays(np.broadcast_to(pose.position, rays.shape), rays, terrain, max_range)
    return hits.xy.mean(axis=0) if hits.ok.all() else None


PARALLAX = 4.0  # a match may sit this many --reproj-px off the homography and still go to PnP (relief's parallax)


@dataclass(frozen=True)
class TerrainSource:
    """The DEM localize lifts tile pixels onto, as plain data a worker opens once (cluster/cache.py)."""

    path: str
    crs_wkt: str | None
    bounds: tuple  # the dataset's map, metres
    stamp: tuple  # the file's size and mtime: a changed file is read again

    @classmethod
    def of(cls, path: Path, crs_wkt: str | None, bounds) -> "TerrainSource":
        """The DEM of a dataset's map.

        Args:
            path: the DEM.
            crs_wkt: the dataset's CRS.
            bounds: its map's (minx, miny, maxx, maxy), metres.

        Returns:
            The TerrainSource (an absolute path: workers may run elsewhere).
        """
        st = Path(path).stat()
        return cls(str(Path(path).resolve()), crs_wkt, tuple(float(b) for b in bounds), (st.st_size, st.st_mtime_ns))

    def terrain(self) -> Terrain:
        """The DEM over the map and 1 km around it where it reaches (cameras and footprints stray past a map's
        tiles), read once per worker process."""
        return shared(("localize-dem", self), lambda: open_dem(Path(self.path), self.crs_wkt, self.bounds,
                                                               margin=1000.0))


@dataclass
class PnPResult:
    """What PnP made of a query's chosen match: its point (per --query-location), the camera's attitude and
    position, the inliers; or why PnP gave nothing (the homography's estimate then stands)."""

    xy: np.ndarray | None
    attitude: Attitude | None
    inliers: int
    reason: str | None = None


def pnp_estimate(m, tile_bounds, tile_shape, photo_shape, cam, terrain: Terrain, reproj_px: float,
                 min_inliers: int, where: str, guess: Attitude | None = None) -> PnPResult:
    """The query's point and camera from its chosen match on the terrain.

    Args:
        m: the chosen matching/match.py Match (its transform and every ratio-test correspondence).
        tile_bounds: the tile's ground bounds.
        tile_shape: the tile image's (h, w).
        photo_shape: the photo file's (h, w).
        cam: the query's estimate.QueryCamera (its intrinsics are needed).
        terrain: the DEM.
        reproj_px: the homography's inlier threshold in tile pixels; PnP's is the same on the ground.
        min_inliers: fewer PnP inliers give nothing.
        where: 'footprint' (the mean of the corners' ground points on the terrain) or 'camera' (below it).
        guess: the homography's attitude (estimate.attitude_from): a second start for PnP.

    Returns:
        The PnPResult.
    """
    k = cam.intrinsics()
    if k is None:
        return PnPResult(None, None, 0, "PnP needs the query's intrinsics, which the dataset does not record")
    projected, _ = apply(m.transform, m.all_src.astype(np.float64))
    near = np.linalg.norm(projected - m.all_dst, axis=1) <= PARALLAX * reproj_px
    tile_per_photo = math.sqrt(abs(np.linalg.det(m.transform[:2, :2])))  # tile pixels per photo pixel, near enough
    model_per_photo = cam.width / photo_shape[1]
    pose = solve_pose(m.all_src[near], m.all_dst[near], tile_bounds, tile_shape, photo_shape, k,
                      (cam.width, cam.height), terrain, reproj_px * model_per_photo / max(tile_per_photo, 1e-9),
                      min_inliers, guess)
    if pose.position is None:
        return PnPResult(None, None, pose.inliers, pose.reason)
    if where == "camera":
        xy = pose.position[:2].copy()
    else:
        xy = footprint_centre(pose, k, (cam.width, cam.height), terrain)
        if xy is None:
            return PnPResult(None, None, pose.inliers, "PnP: a corner of the solved view misses the DEM")
    roll, pitch, yaw = angles_of(pose.rotation)
    ground = float(terrain.height(pose.position[0], pose.position[1]))
    position = np.array([pose.position[0], pose.position[1], pose.position[2] - ground])
    return PnPResult(xy, Attitude(yaw, roll, pitch, position, z=float(pose.position[2])), pose.inliers)
