"""`gtauav synth map --world 2`: the second-generation world (synth/world.py) as GeoTIFFs, strip by strip.

The view from above (RGB, the albedo a renderer shades) and, when asked, the DSM (terrain with roofs and tree
crowns) on the same grid, and the DEM (the terrain alone) on a grid DEM_CELLS times coarser; all three with one
georeferencing, generated in bounded memory at any size.
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path

import numpy as np

from ..tables.atomic import atomic_path, refuse_existing
from .world import world_window

STRIP = 256  # rows generated and written at a time
DEM_CELLS = 4  # a DEM cell spans this many pixels a side


def _profile(width: int, height: int, res: float, origin, crs, count: int, dtype: str) -> dict:
    from rasterio.transform import from_origin

    profile = {"driver": "GTiff", "width": width, "height": height, "count": count, "dtype": dtype,
               "transform": from_origin(origin[0], origin[1], res, res), "tiled": True, "blockxsize": 256,
               "blockysize": 256, "compress": "deflate", "BIGTIFF": "IF_SAFER"}
    if count == 3:
        profile["photometric"] = "RGB"
    if crs:
        profile["crs"] = crs
    return profile


def write_world(path: Path, size: int = 2048, gsd: float = 0.5, seed: int = 0, crs: str | None = "EPSG:32633",
                origin: tuple[float, float] = (500000.0, 4500000.0), relief_m: float = 60.0,
                dsm: Path | None = None, dem: Path | None = None, overwrite: bool = False,
                season: str = "summer") -> list[Path]:
    """Write the world's view from above, and its DSM and DEM when paths are given.

    Args:
        path: the RGB GeoTIFF.
        size: its side, pixels.
        gsd: metres per pixel.
        seed: the world.
        crs: its CRS (None: a local metric frame).
        origin: the north-west corner, metres.
        relief_m: the hills' relief.
        dsm: the DSM's file (float32, metres, on the RGB's grid), or None.
        dem: the DEM's file (float32, cells DEM_CELLS pixels wide), or None.
        overwrite: replace existing files.
        season: the land cover's season (synth/world.py's SEASONS); the DSM and DEM are the same in every season.

    Returns:
        The files written.

    Raises:
        DatasetError: a file exists and ``overwrite`` is not given.
    """
    import rasterio
    from rasterio.windows import Window

    outs = [Path(p) for p in (path, dsm, dem) if p is not None]
    for p in outs:
        refuse_existing(p, overwrite)
    with ExitStack() as files:  # the writers close before their atomic paths commit (last in, first out)
        tmp_rgb = files.enter_context(atomic_path(Path(path)))
        tmp_dsm = None if dsm is None else files.enter_context(atomic_path(Path(dsm)))
        files.enter_context(rasterio.Env(GDAL_PAM_ENABLED="NO"))
        out_rgb = files.enter_context(rasterio.open(tmp_rgb, "w", **_profile(size, size, gsd, origin, crs, 3, "uint8")))
        out_dsm = None if tmp_dsm is None else files.enter_context(
            rasterio.open(tmp_dsm, "w", **_profile(size, size, gsd, origin, crs, 1, "float32")))
        for r0 in range(0, size, STRIP):
            h = min(STRIP, size - r0)
            rgb, top, _ = world_window(0, r0, size, h, gsd, seed, relief_m, season=season)
            out_rgb.write(np.moveaxis(rgb, -1, 0), window=Window(0, r0, size, h))
            if out_dsm is not None:
                out_dsm.write(top.astype(np.float32), 1, window=Window(0, r0, size, h))
    if dem is not None:
        cells, res = -(-size // DEM_CELLS), gsd * DEM_CELLS
        with atomic_path(Path(dem)) as tmp, rasterio.open(tmp, "w", **_profile(cells, cells, res, origin, crs, 1,
                                                                               "float32")) as out:
            _, _, ground = world_window(0, 0, cells, cells, res, seed, relief_m, colour=False)
            out.write(ground.astype(np.float32), 1)
    return outs
