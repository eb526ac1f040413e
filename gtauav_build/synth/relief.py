"""Synthetic relief: hills and valleys as a pure function of ground position and seed, and its DEM file.

z(x, y) is a sum of a few seeded plane waves (wavelengths 150-900 m, random
headings and phases) scaled to ``relief`` metres from the lowest to the highest
possible point, so any window of any size is generated on its own and two runs
with one seed agree to the bit. It is smooth (slopes stay below about 45
degrees for relief up to a few hundred metres), which is what the footprints
on terrain are checked against: `gtauav synth map --dem` writes it beside the
world.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..tables.atomic import atomic_path, refuse_existing

WAVES = 6


def _waves(seed: int):
    rng = np.random.default_rng([seed, 0x7E11EF])
    wavelength = rng.uniform(150.0, 900.0, WAVES)
    heading = rng.uniform(0.0, np.pi, WAVES)
    phase = rng.uniform(0.0, 2 * np.pi, WAVES)
    weight = (wavelength / wavelength.max()) ** 1.5  # long waves carry the relief, short ones the texture
    return wavelength, heading, phase, weight / weight.sum()


def relief(x, y, seed: int = 0, relief_m: float = 120.0, base: float = 0.0) -> np.ndarray:
    """Heights of the synthetic terrain.

    Args:
        x, y: ground coordinates, metres (arrays of one shape).
        seed: the terrain.
        relief_m: metres from the lowest possible point to the highest.
        base: the lowest possible point's height.

    Returns:
        z in metres, in [base, base + relief_m].
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    wavelength, heading, phase, weight = _waves(seed)
    s = np.zeros(np.broadcast(x, y).shape)
    for lam, th, ph, w in zip(wavelength, heading, phase, weight):
        s += w * np.sin(2 * np.pi * (x * np.cos(th) + y * np.sin(th)) / lam + ph)
    return base + relief_m * (s + 1.0) / 2.0


def write_dem(path: Path, width_m: float, height_m: float, origin: tuple[float, float], crs: str | None,
              seed: int = 0, res: float = 2.0, relief_m: float = 120.0, overwrite: bool = False) -> Path:
    """Write the synthetic terrain as a float32 GeoTIFF DEM.

    Args:
        path: the file.
        width_m, height_m: the area, metres east and south of ``origin``.
        origin: its north-west corner.
        crs: the CRS (None: a local metric frame).
        seed: the terrain.
        res: cell size, metres.
        relief_m: metres from the lowest possible point to the highest.
        overwrite: replace an existing file.

    Returns:
        The path.
    """
    import rasterio
    from rasterio.transform import from_origin

    path = Path(path)
    refuse_existing(path, overwrite)
    cols, rows = int(np.ceil(width_m / res)), int(np.ceil(height_m / res))
    x = origin[0] + (np.arange(cols) + 0.5) * res
    y = origin[1] - (np.arange(rows) + 0.5) * res
    z = relief(x[None, :], y[:, None], seed, relief_m).astype(np.float32)
    profile = {"driver": "GTiff", "width": cols, "height": rows, "count": 1, "dtype": "float32",
               "transform": from_origin(origin[0], origin[1], res, res), "compress": "deflate", "tiled": True}
    if crs:
        profile["crs"] = crs
    with atomic_path(path) as tmp, rasterio.open(tmp, "w", **profile) as dst:
        dst.write(z, 1)
    return path
