"""`gtauav synth ortho`: a true orthophoto of a world under another sun (the satellite side of a pair).

Every pixel of the mosaic is lifted onto the DEM (its centre's ground height), shaded and shadowed there by
synth/sunlight.py, and written with the mosaic's own georeferencing, bands and mask: the drone side rendered
with `render --dem --sun` under one sun and this ortho under another differ as two captures of one place do.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geo.terrain import open_dem
from ..tables.atomic import atomic_path, refuse_existing
from ..tables.images import check_declared_raster
from ..tiles.source import open_mosaic
from .sunlight import Sun, shade_image, shading

STRIP_ROWS = 256  # rows shaded and written at a time


def write_true_ortho(mosaic_path: Path, dem_path: Path, out: Path, sun: Sun, overwrite: bool = False) -> Path:
    """Write MOSAIC lit by ``sun`` over the DEM to ``out``, strip by strip (bounded memory at any size).

    Args:
        mosaic_path: the orthomosaic (north-up GeoTIFF).
        dem_path: its terrain (any CRS, covering the mosaic).
        out: the GeoTIFF to write (same size, CRS, transform, bands and nodata as the mosaic).
        sun: the sun.
        overwrite: replace ``out``.

    Returns:
        ``out``.

    Raises:
        DatasetError: ``out`` exists and not ``overwrite``.
        InputError: the DEM does not cover the mosaic, or a file cannot be read.
    """
    import rasterio
    from rasterio.windows import Window

    out = Path(out)
    refuse_existing(out, overwrite)
    with open_mosaic(mosaic_path) as mosaic:
        check_declared_raster(mosaic.path, mosaic.width, mosaic.height, len(mosaic.color_bands), 1, "mosaic")
        terrain = open_dem(dem_path, mosaic.crs_wkt, mosaic.bounds)
        colour = [b - 1 for b in mosaic.color_bands]
        x0, y0, rx, ry = mosaic.x0, mosaic.y0, mosaic.res_x, mosaic.res_y
    with rasterio.open(mosaic_path) as src, atomic_path(out) as tmp:
        if src.dtypes[0] != "uint8":
            raise InputError(f"{mosaic_path}: {src.dtypes[0]} pixels; synth ortho shades 8-bit imagery (convert it "
                             "first, e.g. gdal_translate -ot Byte -scale)")
        profile = src.profile | {"driver": "GTiff", "BIGTIFF": "IF_SAFER"}
        with rasterio.Env(GDAL_PAM_ENABLED="NO"), rasterio.open(tmp, "w", **profile) as dst:
            xs = x0 + (np.arange(src.width) + 0.5) * rx
            for r0 in range(0, src.height, STRIP_ROWS):
                win = Window(0, r0, src.width, min(STRIP_ROWS, src.height - r0))
                data = src.read(window=win)
                ys = y0 - (r0 + np.arange(win.height) + 0.5) * ry
                x, y = np.meshgrid(xs, ys)
                xyz = np.stack([x.ravel(), y.ravel(), terrain.height(x.ravel(), y.ravel())], -1)
                factor = shading(terrain, xyz, sun).reshape(x.shape)
                data[colour] = np.moveaxis(shade_image(np.moveaxis(data[colour], 0, -1), factor), -1, 0)
                dst.write(data, window=win)
    return out
