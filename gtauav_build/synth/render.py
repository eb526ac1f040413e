"""Drone views rendered from an orthomosaic with the camera model of `pair`.

Inverse mapping: every output pixel centre (u + 1/2, v + 1/2) is cast as a ray
(geo/camera.py), met with the ground, and the mosaic is sampled there
bilinearly. To avoid aliasing when the view is coarser than the mosaic, the
sample comes from a level of an in-memory 2x area pyramid of the mosaic whose
pixels are no larger than the view's (median) ground pixel, so bilinear
sampling never skips source pixels by more than 2x.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from ..errors import InputError, UsageError
from ..geo.camera import rotation
from ..geo.terrain import Terrain, cast_view_xyz
from ..tables.images import check_declared_raster
from ..tiles.source import Mosaic
from .sunlight import Sun, shade_view

# the in-memory copy of the mosaic is at most this many bytes (a larger mosaic is read decimated)
TEXTURE_BUDGET = 1 << 30
RENDER_VERSION = 1  # raise when a change to the renderer changes its pixels: views record it, reruns redraw
RENDER_BISECTIONS = 24  # a view's rays on terrain: a step's bracket shrinks 2^24-fold, far below a texture pixel
RENDER_TOLERANCE = 0.01  # metres above the ground at which a view's ray has met it (texture pixels are decimetres)


@dataclass
class Texture:
    """The mosaic as an image pyramid in memory. levels[k] has pixels 2**k x base_res."""

    levels: list[np.ndarray]
    x0: float
    y0: float
    res_x: float
    res_y: float
    bounds: tuple[float, float, float, float]

    @classmethod
    def from_mosaic(cls, mosaic: Mosaic, budget: int = TEXTURE_BUDGET) -> "Texture":
        """The mosaic's pixels, downsampled to fit ``budget`` bytes, as a texture to render from."""
        check_declared_raster(mosaic.path, mosaic.width, mosaic.height, len(mosaic.color_bands), 1, "mosaic")
        scale = max(1, math.ceil(math.sqrt(mosaic.width * mosaic.height * 3 / budget)))
        if scale == 1:
            rgb, _ = mosaic.read(0, mosaic.height, 0, mosaic.width)
        else:
            from rasterio.enums import Resampling

            data = mosaic._ds.read(mosaic.color_bands, out_shape=(len(mosaic.color_bands), mosaic.height // scale,
                                   mosaic.width // scale), resampling=Resampling.average)
            rgb = np.moveaxis(data, 0, -1)
            if rgb.shape[-1] == 1:
                rgb = np.repeat(rgb, 3, -1)
        res_x = mosaic.width_m / rgb.shape[1]
        res_y = mosaic.height_m / rgb.shape[0]
        levels = [np.ascontiguousarray(rgb)]
        while min(levels[-1].shape[:2]) >= 64:
            h, w = levels[-1].shape[:2]
            levels.append(cv2.resize(levels[-1][: h // 2 * 2, : w // 2 * 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
        return cls(levels, mosaic.x0, mosaic.y0, res_x, res_y, mosaic.bounds)


def ground_points(x, y, alt, roll, pitch, yaw, fx, fy, cx, cy, width, height) -> np.ndarray:
    """Where every pixel centre of one view meets flat ground.

    Args:
        x, y, alt, roll, pitch, yaw: the pose (metres, degrees).
        fx, fy, cx, cy: intrinsics in pixels of this view's size.
        width, height: the view's size.

    Returns:
        (height, width, 2) ground x, y; NaN where the ray misses the ground.
    """
    out = np.empty((int(height), int(width), 2))
    rot = np.ascontiguousarray(rotation([roll], [pitch], [yaw])[0])
    _flat_ground(rot, float(x), float(y), float(alt), float(fx), float(fy), float(cx), float(cy), out)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _flat_ground(rot, x, y, alt, fx, fy, cx, cy, out):
    """ground_points' kernel: each pixel centre's camera ray ((u - cx) / fx, (v - cy) / fy, 1) turned by ``rot``
    (not normalised: only its direction counts) and met with z = 0 under a camera ``alt`` up; compiled because a
    4000 x 2250 view's per-pixel arrays took most of its rendering in numpy."""
    for v in range(out.shape[0]):
        rv = (v + 0.5 - cy) / fy
        for u in range(out.shape[1]):
            ru = (u + 0.5 - cx) / fx
            dx = ru * rot[0, 0] + rv * rot[0, 1] + rot[0, 2]
            dy = ru * rot[1, 0] + rv * rot[1, 1] + rot[1, 2]
            dz = ru * rot[2, 0] + rv * rot[2, 1] + rot[2, 2]
            if dz < 0:
                t = -alt / dz
                out[v, u, 0], out[v, u, 1] = x + t * dx, y + t * dy
            else:
                out[v, u, 0], out[v, u, 1] = np.nan, np.nan


def terrain_points(pose: dict, width: int, height: int, terrain: Terrain, max_range: float = 1e5) -> np.ndarray:
    """Where every pixel centre of one view meets a terrain (geo/terrain.py), in 3D.

    Args:
        pose: x, y, cam_z (the camera's height in the terrain's datum), roll, pitch, yaw, fx, fy, cx, cy.
        width, height: the view's size.
        terrain: the ground.
        max_range: metres; rays meeting the ground farther away count as misses.

    Returns:
        (height, width, 3) ground x, y, z; NaN where the ray misses the ground or leaves the terrain.
    """
    rot = rotation([pose["roll"]], [pose["pitch"]], [pose["yaw"]])[0]
    xyz, _ = cast_view_xyz(rot, (pose["x"], pose["y"], pose["cam_z"]), (pose["fx"], pose["fy"], pose["cx"],
                           pose["cy"]), width, height, terrain, max_range, RENDER_BISECTIONS, RENDER_TOLERANCE)
    return xyz.reshape(height, width, 3)


def render_view(tex: Texture, pose: dict, width: int, height: int, terrain: Terrain | None = None,
                sun: Sun | None = None) -> np.ndarray:
    """One drone view of the texture.

    Args:
        tex: the mosaic's Texture.
        pose: x, y, alt, roll, pitch, yaw, fx, fy, cx, cy (intrinsics for this size); with ``terrain`` also
            cam_z, the camera's height in its datum.
        width, height: the view's size.
        terrain: the ground each pixel's ray meets (None: flat ground, z = 0 under a camera ``alt`` up).
        sun: with ``terrain``, shade the view under this sun, cast shadows included (synth/sunlight.py).

    Returns:
        RGB uint8 (height, width, 3).

    Raises:
        UsageError: a size below one pixel.
        InputError: part of the view looks above the horizon, off the terrain or outside the mosaic.
    """
    if width < 1 or height < 1:
        raise UsageError(f"image size {width}x{height}: both sides must be at least 1 pixel")
    if terrain is None:
        g = ground_points(pose["x"], pose["y"], pose["alt"], pose["roll"], pose["pitch"], pose["yaw"],
                          pose["fx"], pose["fy"], pose["cx"], pose["cy"], width, height)
        xyz = None
    else:
        xyz = terrain_points(pose, width, height, terrain)
        g = xyz  # the kernels below read x and y only
    res = max(tex.res_x, tex.res_y)
    thresholds = _level_thresholds(res, len(tex.levels))
    finite, lo_x, lo_y, hi_x, hi_y, count, below, above = _ground_extent(np.ascontiguousarray(g), thresholds)
    if not finite:
        raise InputError(f"pose of {pose.get('image', '?')}: part of the view looks above the horizon"
                         + (" or leaves the DEM" if terrain is not None else ""))
    minx, miny, maxx, maxy = tex.bounds
    if lo_x < minx or hi_x > maxx or lo_y < miny or hi_y > maxy:
        raise InputError(f"pose of {pose.get('image', '?')}: the view reaches outside the mosaic {tex.bounds}")
    level = _median_level(count, below, above, res, len(tex.levels)) if width > 1 and height > 1 else 0
    k = 2**level
    map_x, map_y = np.empty((height, width), np.float32), np.empty((height, width), np.float32)
    _texture_coords(g, tex.x0, tex.y0, tex.res_x * k, tex.res_y * k, map_x, map_y)
    img = cv2.remap(tex.levels[level], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if sun is None or xyz is None:
        return img
    return shade_view(img, terrain, xyz, sun)


def texture_level(gsd: float, res: float, levels: int) -> int:
    """The texture level a view of ground pixel ``gsd`` samples: the coarsest whose pixels (2^k x ``res``) are no
    larger than the view's.

    Args:
        gsd: the view's ground pixel size (the median spacing of neighbouring pixel centres), metres.
        res: the texture's coarser pixel side at level 0, metres.
        levels: how many levels the texture has.

    Returns:
        The level, 0 to levels - 1.
    """
    return int(np.clip(math.floor(math.log2(max(gsd / res, 1.0))), 0, levels - 1))


@functools.lru_cache(maxsize=64)
def _level_thresholds(res: float, levels: int) -> np.ndarray:
    """For k = 1 .. levels - 1 the smallest float64 spacing whose texture_level is k or more (bisection on the
    ordered bit patterns of positive doubles; texture_level never falls as the spacing grows)."""
    out = []
    for k in range(1, levels):
        lo, hi = 0, np.float64(np.inf).view(np.int64).item()  # texture_level(lo) < k <= texture_level(hi)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if texture_level(np.int64(mid).view(np.float64).item(), res, levels) >= k:
                hi = mid
            else:
                lo = mid
        out.append(np.int64(hi).view(np.float64).item())
    return np.array(out, np.float64)


def _median_level(count, below, above, res: float, levels: int) -> int:
    """texture_level of the median of a view's pixel spacings, from _ground_extent's counts between the thresholds:
    exactly np.median's (the two middle values' mean when there are an even number), without sorting them."""
    n = int(count.sum())
    level = 0
    for k in range(1, levels):
        under = int(count[:k].sum())  # spacings below threshold k
        if n % 2 == 0 and under == n // 2:  # the middle pair straddles the threshold: their mean decides
            median = (float(below[:k].max()) + float(above[k:].min())) / 2
            reaches = texture_level(median, res, levels) >= k
        else:
            reaches = under <= n // 2 - (n % 2 == 0)  # both middle values (or the one) at or past the threshold
        if not reaches:
            break
        level = k
    return level


@numba.njit(cache=True, nogil=True)
def _ground_extent(g, thresholds):
    """Whether every ground point is finite, their bounds (min x, min y, max x, max y), and for the distances between
    horizontal and vertical neighbours (the view's ground pixel sizes) how many fall between consecutive
    ``thresholds`` (bin j: at least j of them reached), each bin's largest and smallest (one pass: what it
    gathers is meaningless, and not used, once a point is not finite)."""
    h, w = g.shape[0], g.shape[1]
    lo_x, lo_y, hi_x, hi_y = np.inf, np.inf, -np.inf, -np.inf
    bins = len(thresholds) + 1
    count, below, above = np.zeros(bins, np.int64), np.full(bins, -np.inf), np.full(bins, np.inf)
    for i in range(h):
        for j in range(w):
            x, y = g[i, j, 0], g[i, j, 1]
            if not (np.isfinite(x) and np.isfinite(y)):
                return False, lo_x, lo_y, hi_x, hi_y, count, below, above
            lo_x, hi_x, lo_y, hi_y = min(lo_x, x), max(hi_x, x), min(lo_y, y), max(hi_y, y)
            if j + 1 < w:
                _bin_spacing(g[i, j + 1, 0] - x, g[i, j + 1, 1] - y, thresholds, count, below, above)
            if i + 1 < h:
                _bin_spacing(g[i + 1, j, 0] - x, g[i + 1, j, 1] - y, thresholds, count, below, above)
    return True, lo_x, lo_y, hi_x, hi_y, count, below, above


@numba.njit(cache=True, nogil=True, inline="always")
def _bin_spacing(a, b, thresholds, count, below, above):
    """One neighbour distance sqrt(a^2 + b^2) into _ground_extent's bins."""
    s = np.sqrt(a * a + b * b)
    k = 0
    while k < len(thresholds) and s >= thresholds[k]:
        k += 1
    count[k] += 1
    below[k], above[k] = max(below[k], s), min(above[k], s)


@numba.njit(cache=True, nogil=True)
def _texture_coords(g, x0, y0, res_x, res_y, map_x, map_y):
    """Each ground point's column and row in a texture level of pixels ``res_x`` by ``res_y`` (pixel centres at
    whole numbers, as cv2.remap samples), computed in float64 and rounded to float32 as numpy's steps were."""
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            map_x[i, j] = np.float32((g[i, j, 0] - x0) / res_x - 0.5)
            map_y[i, j] = np.float32((y0 - g[i, j, 1]) / res_y - 0.5)
