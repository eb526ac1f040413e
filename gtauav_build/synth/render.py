"""Drone views rendered from an orthomosaic with the camera model of `pair`.

Inverse mapping: every output pixel centre (u + 1/2, v + 1/2) is cast as a ray
(geo/camera.py), met with the ground, and the mosaic is sampled there
bilinearly. To avoid aliasing when the view is coarser than the mosaic, the
sample comes from a level of an in-memory 2x area pyramid of the mosaic whose
pixels are no larger than the view's (median) ground pixel, so bilinear
sampling never skips source pixels by more than 2x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from ..errors import InputError, UsageError
from ..geo.camera import pixel_rays, rotation
from ..geo.terrain import Terrain, cast_view
from ..tables.images import check_declared_raster
from ..tiles.source import Mosaic
from .sunlight import Sun, shade_image, view_shading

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
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = pixel_rays(u, v, fx, fy, cx, cy)
    r = rotation([roll], [pitch], [yaw])[0]
    d = rays @ r.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[..., 2] < 0, -alt / d[..., 2], np.nan)
    return np.stack([x + t * d[..., 0], y + t * d[..., 1]], -1)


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
    hits = cast_view(rot, (pose["x"], pose["y"], pose["cam_z"]), (pose["fx"], pose["fy"], pose["cx"], pose["cy"]),
                     width, height, terrain, max_range, bisections=RENDER_BISECTIONS, tol=RENDER_TOLERANCE)
    return np.concatenate([hits.xy, hits.z[:, None]], 1).reshape(height, width, 3)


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
        g = xyz[..., :2]
    spacing = np.empty(height * (width - 1) + (height - 1) * width)
    finite, lo_x, lo_y, hi_x, hi_y = _ground_extent(np.ascontiguousarray(g), spacing)
    if not finite:
        raise InputError(f"pose of {pose.get('image', '?')}: part of the view looks above the horizon"
                         + (" or leaves the DEM" if terrain is not None else ""))
    minx, miny, maxx, maxy = tex.bounds
    if lo_x < minx or hi_x > maxx or lo_y < miny or hi_y > maxy:
        raise InputError(f"pose of {pose.get('image', '?')}: the view reaches outside the mosaic {tex.bounds}")
    # the view's ground pixel size: median spacing of neighbouring pixel centres
    view_gsd = float(np.median(spacing)) if width > 1 and height > 1 else tex.res_x
    level = int(np.clip(math.floor(math.log2(max(view_gsd / max(tex.res_x, tex.res_y), 1.0))), 0, len(tex.levels) - 1))
    k = 2**level
    map_x = ((g[..., 0] - tex.x0) / (tex.res_x * k) - 0.5).astype(np.float32)
    map_y = ((tex.y0 - g[..., 1]) / (tex.res_y * k) - 0.5).astype(np.float32)
    img = cv2.remap(tex.levels[level], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if sun is None or xyz is None:
        return img
    return shade_image(img, view_shading(terrain, xyz, sun))


@numba.njit(cache=True, nogil=True)
def _ground_extent(g, spacing):
    """Whether every ground point is finite, their bounds (min x, min y, max x, max y), and into ``spacing`` the
    distances between horizontal neighbours (row by row) then vertical ones: the view's ground pixel sizes."""
    h, w = g.shape[0], g.shape[1]
    lo_x, lo_y, hi_x, hi_y = np.inf, np.inf, -np.inf, -np.inf
    for i in range(h):
        for j in range(w):
            x, y = g[i, j, 0], g[i, j, 1]
            if not (np.isfinite(x) and np.isfinite(y)):
                return False, lo_x, lo_y, hi_x, hi_y
            lo_x, hi_x, lo_y, hi_y = min(lo_x, x), max(hi_x, x), min(lo_y, y), max(hi_y, y)
    k = 0
    for i in range(h):
        for j in range(w - 1):
            a, b = g[i, j + 1, 0] - g[i, j, 0], g[i, j + 1, 1] - g[i, j, 1]
            spacing[k] = np.sqrt(a * a + b * b)
            k += 1
    for i in range(h - 1):
        for j in range(w):
            a, b = g[i + 1, j, 0] - g[i, j, 0], g[i + 1, j, 1] - g[i, j, 1]
            spacing[k] = np.sqrt(a * a + b * b)
            k += 1
    return True, lo_x, lo_y, hi_x, hi_y


STYLES = {
    "none": {},
    "mild": {"exposure": 0.15, "colour": 0.06, "blur": 0.6, "noise": 3.0, "haze": 0.08, "shadows": 0.15},
    "strong": {"exposure": 0.3, "colour": 0.12, "blur": 1.2, "noise": 6.0, "haze": 0.2, "shadows": 0.3},
}


def apply_style(img: np.ndarray, style: str, seed: int) -> np.ndarray:
    """A controllable domain gap between drone and satellite views.

    Args:
        img: RGB uint8.
        style: one of STYLES ("none" returns the image unchanged).
        seed: the image's own seed (its exposure, colour, shadow and haze draws).

    Returns:
        The styled image.

    Raises:
        UsageError: an unknown style.
    """
    p = STYLES.get(style)
    if p is None:
        raise UsageError(f"--style {style!r}: choose one of {', '.join(STYLES)}")
    if not p:
        return img
    rng = np.random.default_rng(seed)
    out = img.astype(np.float32)
    out *= 1.0 + rng.uniform(-p["exposure"], p["exposure"])
    out *= 1.0 + rng.uniform(-p["colour"], p["colour"], size=3)
    h, w = out.shape[:2]
    # soft cloud-like shadows: a smooth random field, darkening up to `shadows`
    field = cv2.resize(rng.uniform(0, 1, (4, 4)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    out *= (1.0 - p["shadows"] * np.clip(field, 0, 1))[..., None]
    haze = rng.uniform(0, p["haze"])
    out = out * (1 - haze) + 210.0 * haze
    sigma = rng.uniform(0, p["blur"])
    if sigma > 0.05:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    out += rng.normal(0, p["noise"], out.shape)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
