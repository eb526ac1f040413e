"""Sunlight on terrain: Lambertian shading and cast shadows from a sun's azimuth and elevation (docs/terrain.md).

An orthomosaic already holds the light of its own capture on flat ground, so the
shading is relative to flat ground: a pixel's colour is multiplied by

    (AMBIENT + (1 - AMBIENT) * lit * max(0, n . s)) / (AMBIENT + (1 - AMBIENT) * s_z)

where n is the terrain's normal there, s the unit vector toward the sun and lit
0 where the terrain stands between the point and the sun (geo/terrain.shadowed).
Flat open ground keeps its colour exactly; slopes facing the sun brighten, those
facing away darken, and shadows keep the sky's AMBIENT share of the light.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..errors import UsageError
from ..geo.terrain import Terrain, shadowed, surface_facing

AMBIENT = 0.35  # the share of a surface's light that comes from the sky, not the sun (it lights shadows too)
RANDOM_ELEVATION = (20.0, 70.0)  # degrees: `--sun random` draws from this range, any azimuth


@dataclass(frozen=True)
class Sun:
    """The sun seen from the ground: azimuth in degrees clockwise from north, elevation above the horizon."""

    azimuth: float
    elevation: float

    def towards(self) -> np.ndarray:
        """The unit vector from the ground to the sun (x east, y north, z up)."""
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def parse_sun(text: str | None) -> Sun | str | None:
    """`--sun`: "AZ,EL" in degrees, "random" (seeded per view) or "none".

    Args:
        text: the option's value (None: none).

    Returns:
        A Sun, "random", or None.

    Raises:
        UsageError: anything else, or an elevation outside (0, 90].
    """
    if text is None or text.strip().lower() == "none":
        return None
    if text.strip().lower() == "random":
        return "random"
    try:
        az, el = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--sun {text!r}: give AZIMUTH,ELEVATION in degrees (e.g. 135,40), random or none") from None
    if not 0 < el <= 90 or not math.isfinite(az):
        raise UsageError(f"--sun {text!r}: the elevation must be above the horizon, in (0, 90] degrees")
    return Sun(az % 360.0, el)


def view_sun(spec: Sun | str | None, seed: int, row: int) -> Sun | None:
    """The sun of one view: ``spec`` itself, or for "random" a draw that depends only on the seed and the row.

    Args:
        spec: parse_sun's result.
        seed: the run's seed.
        row: the view's pose row.

    Returns:
        The Sun, or None (no shading).
    """
    if spec != "random":
        return spec
    rng = np.random.default_rng([seed, row, 0x5A17])
    return Sun(float(rng.uniform(0.0, 360.0)), float(rng.uniform(*RANDOM_ELEVATION)))


def shading(terrain: Terrain, xyz: np.ndarray, sun: Sun, lit: np.ndarray | None = None) -> np.ndarray:
    """The factor each point's colour is multiplied by under ``sun`` (the module docstring's formula).

    Args:
        terrain: the surface.
        xyz: (M, 3) points on it (NaN rows: factor 1).
        sun: the sun.
        lit: (M,) the share of each point the sun reaches, when already known; else each point's own shadow ray.

    Returns:
        (M,) float32 factors: 1 on open flat ground.
    """
    s = sun.towards()
    out = np.ones(len(xyz), np.float32)
    ok = np.isfinite(xyz[:, 2])
    p = xyz[ok]
    direct = np.maximum(surface_facing(terrain, p[:, 0], p[:, 1], s), 0.0)
    direct *= (~shadowed(p, s, terrain)) if lit is None else lit[ok]
    out[ok] = (AMBIENT + (1 - AMBIENT) * direct) / (AMBIENT + (1 - AMBIENT) * s[2])
    return out


def shade_view(img: np.ndarray, terrain: Terrain, xyz: np.ndarray, sun: Sun) -> np.ndarray:
    """A view's pixels shaded under ``sun``: :func:`shade_image` of :func:`shading`'s factors, its shadows cast from
    every other pixel of every other row.

    The sunlit share between those pixels is interpolated bilinearly (a quarter of the shadow rays; a shadow's
    edge softens over two pixels, and a shadow narrower than that can fade). The factors and the shading are one
    compiled pass in numpy's arithmetic (float64 factors rounded to float32, float32 pixels): the same bytes.

    Args:
        img: RGB uint8 (H, W, 3), the unshaded view.
        terrain: the surface.
        xyz: (H, W, 3) each pixel's ground point (NaN: factor 1).
        sun: the sun.

    Returns:
        (H, W, 3) uint8.
    """
    import cv2

    h, w = xyz.shape[:2]
    s = sun.towards()
    coarse = xyz[::2, ::2]
    flat = coarse.reshape(-1, 3)
    lit = np.ones(len(flat), np.float32)
    ok = np.isfinite(flat[:, 2])
    lit[ok] = ~shadowed(flat[ok], s, terrain)
    # coarse sample (i, j) sits on pixel (2i, 2j): sample the grid there, exactly, for every pixel
    map_x = np.broadcast_to((np.arange(w, dtype=np.float32) / 2)[None, :], (h, w))
    map_y = np.broadcast_to((np.arange(h, dtype=np.float32) / 2)[:, None], (h, w))
    share = cv2.remap(lit.reshape(coarse.shape[:2]), np.ascontiguousarray(map_x), np.ascontiguousarray(map_y),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    on = np.isfinite(xyz[..., 2])
    cos = surface_facing(terrain, xyz[..., 0][on], xyz[..., 1][on], s)
    out = np.empty_like(img)
    _shade_pixels(np.ascontiguousarray(img), on, cos, share, AMBIENT, 1 - AMBIENT, AMBIENT + (1 - AMBIENT) * s[2], out)
    return out


@numba.njit(cache=True, nogil=True)
def _shade_pixels(img, on, cos, share, ambient, sunlit, flat, out):
    """shade_image(img, shading(...)) for one view: each pixel with a ground point (``on``, in row-major order
    with ``cos``) gets (ambient + sunlit * max(cos, 0) * share) / flat in float64, rounded to float32, the others
    1; the pixels times it in float32, plus a half, clipped and truncated as numpy's astype."""
    k = 0
    half, lo, hi = np.float32(0.5), np.float32(0.0), np.float32(255.0)
    for i in range(img.shape[0]):
        for j in range(img.shape[1]):
            f = np.float32(1.0)
            if on[i, j]:
                f = np.float32((ambient + sunlit * (max(cos[k], 0.0) * np.float64(share[i, j]))) / flat)
                k += 1
            for c in range(img.shape[2]):
                x = np.float32(img[i, j, c]) * f + half
                out[i, j, c] = np.uint8(min(max(x, lo), hi))


def shade_image(img: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """uint8 (H, W, C) times (H, W) factors, rounded and clipped to 0-255."""
    return np.clip(img.astype(np.float32) * factor[..., None] + 0.5, 0, 255).astype(np.uint8)
