"""A procedural, georeferenced orthomosaic that looks like aerial imagery.

Every pixel is a pure function of its global (row, col), the seed and the
ground resolution, so any window can be generated on its own: a 24576 px map
is written strip by strip in bounded memory, and two windows of one world
never repeat each other (the lattice values come from a hash, not a tiled
texture). Feature sizes are in metres, so a map looks alike at any gsd.

Land cover, from coarse to fine: water (low "elevation" noise), forest,
fields (a patchwork of parcels with row texture), town (blocks of buildings
between streets), and bare ground; a warped grid of roads crosses it all.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..tables.atomic import atomic_path, refuse_existing

_M1 = np.uint32(0x9E3779B1)
_M2 = np.uint32(0x85EBCA77)
_M3 = np.uint32(0xC2B2AE3D)


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int, salt: int) -> np.ndarray:
    """Uniform [0, 1) from integer lattice coordinates (a murmur-style mix)."""
    with np.errstate(over="ignore"):
        h = ix.astype(np.uint32) * _M1 ^ (iy.astype(np.uint32) * _M2) ^ np.uint32((seed * 7919 + salt * 104729) & 0xFFFFFFFF)
        h ^= h >> np.uint32(15)
        h *= _M3
        h ^= h >> np.uint32(13)
        h *= _M2
        h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


def _value_noise(rows: np.ndarray, cols: np.ndarray, cell: float, seed: int, salt: int) -> np.ndarray:
    """Smooth value noise on a lattice of ``cell`` pixels, separable bilinear with smoothstep."""
    fy, fx = rows / cell, cols / cell
    iy0, ix0 = np.floor(fy).astype(np.int64), np.floor(fx).astype(np.int64)
    ty, tx = fy - iy0, fx - ix0
    ty, tx = ty * ty * (3 - 2 * ty), tx * tx * (3 - 2 * tx)
    ly = np.arange(iy0.min(), iy0.max() + 2)
    lx = np.arange(ix0.min(), ix0.max() + 2)
    lattice = _hash(lx[None, :], ly[:, None], seed, salt)
    a = ix0 - lx[0]
    along_x = lattice[:, a] * (1 - tx)[None, :] + lattice[:, a + 1] * tx[None, :]
    b = iy0 - ly[0]
    return (along_x[b] * (1 - ty)[:, None] + along_x[b + 1] * ty[:, None]).astype(np.float32)


def _fbm(rows, cols, cell, octaves, seed, salt):
    total = np.zeros((len(rows), len(cols)), np.float32)
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        total += amp * _value_noise(rows, cols, cell / 2**k, seed, salt + k)
        norm += amp
        amp *= 0.5
    return total / norm


def _cells(rows, cols, size, seed, salt):
    """Per-pixel random value of the cell of ``size`` pixels it falls in, and the position in it.

    rows, cols: 1-D (a square lattice) or 2-D arrays of the same shape (a warped lattice)."""
    if np.ndim(rows) == 1:
        rows, cols = rows[:, None], cols[None, :]
    iy, ix = np.floor(rows / size).astype(np.int64), np.floor(cols / size).astype(np.int64)
    value = _hash(ix, iy, seed, salt)
    return value, rows / size - iy, cols / size - ix


PALETTE = {
    "water": (38, 62, 78),
    "forest": (46, 70, 40),
    "bare": (150, 135, 110),
    "road": (92, 92, 96),
    "street": (120, 118, 115),
}
CROPS = np.array([(120, 140, 60), (170, 160, 90), (95, 120, 55), (140, 110, 70), (185, 175, 120), (80, 105, 50)], np.float32)
ROOFS = np.array([(150, 70, 60), (110, 110, 115), (180, 175, 165), (90, 80, 75), (200, 190, 180), (130, 95, 70)], np.float32)


def render_window(row0: int, col0: int, height: int, width: int, seed: int = 0, gsd: float = 0.5) -> np.ndarray:
    """Pixels of the procedural world: a pure function of position and seed, so any window of any size.

    Args:
        row0, col0: the window's first row and column.
        height, width: its size.
        seed: the world.
        gsd: metres per pixel.

    Returns:
        RGB uint8 (height, width, 3).
    """
    m = 1.0 / gsd  # pixels per metre
    rows = np.arange(row0, row0 + height, dtype=np.float64)
    cols = np.arange(col0, col0 + width, dtype=np.float64)
    elev = _fbm(rows, cols, 1800 * m, 5, seed, 10)
    cover = _fbm(rows, cols, 900 * m, 4, seed, 20)
    detail = _fbm(rows, cols, 24 * m, 3, seed, 30)
    grain = _hash(cols[None, :].astype(np.int64), rows[:, None].astype(np.int64), seed, 40)

    img = np.empty((height, width, 3), np.float32)
    img[:] = PALETTE["bare"]
    # fields: parcels of 60-160 m with rows along one of two directions
    parcel, py, px = _cells(rows, cols, 110 * m, seed, 50)
    crop = CROPS[(parcel * len(CROPS)).astype(int) % len(CROPS)]
    stripes = np.where(parcel < 0.5, np.sin(rows[:, None] / (3 * m)), np.sin(cols[None, :] / (3 * m)))
    field = crop * (0.9 + 0.08 * stripes[..., None])
    hedge = (np.minimum(np.minimum(py, 1 - py), np.minimum(px, 1 - px)) < 0.03)[..., None]
    field = np.where(hedge, np.array(PALETTE["forest"], np.float32), field)
    # town: ~80 m blocks on a lattice bent by smooth noise (no two districts alike), 12 m streets,
    # buildings of varied roofs
    bend_r = (_fbm(rows, cols, 700 * m, 2, seed, 90) - 0.5) * 160 * m
    bend_c = (_fbm(rows, cols, 700 * m, 2, seed, 91) - 0.5) * 160 * m
    wr, wc = rows[:, None] + bend_r, cols[None, :] + bend_c
    block, by, bx = _cells(wr, wc, 80 * m, seed, 60)
    street = (np.minimum(np.minimum(by, 1 - by), np.minimum(bx, 1 - bx)) < 0.075)
    lot, ly, lx = _cells(wr, wc, 20 * m, seed, 70)
    roof = ROOFS[(lot * len(ROOFS)).astype(int) % len(ROOFS)]
    inset = (np.minimum(np.minimum(ly, 1 - ly), np.minimum(lx, 1 - lx)) > 0.12)
    built = inset & (lot > 0.25)
    town = np.where(built[..., None], roof, np.array((105, 125, 80), np.float32))
    town = np.where(street[..., None], np.array(PALETTE["street"], np.float32), town)

    forest = np.array(PALETTE["forest"], np.float32) * (0.75 + 0.5 * detail[..., None])
    is_town = (cover > 0.6)[..., None]
    is_forest = (cover < 0.38)[..., None]
    is_field = ((cover >= 0.38) & (cover <= 0.6) & (block > 0.15))[..., None]
    img = np.where(is_field, field, img)
    img = np.where(is_forest, forest, img)
    img = np.where(is_town, town, img)
    # roads: a 600 m grid warped by noise, 10 m wide
    warp = (_fbm(rows, cols, 1500 * m, 2, seed, 80) - 0.5) * 400 * m
    ry = np.abs(((rows[:, None] + warp) / (600 * m)) % 1 - 0.5) * 600 * m
    rx = np.abs(((cols[None, :] + warp) / (600 * m)) % 1 - 0.5) * 600 * m
    road = (np.minimum(ry, rx) > 295 * m)[..., None]
    img = np.where(road, np.array(PALETTE["road"], np.float32), img)
    water = (elev < 0.36)[..., None]
    shore = ((elev >= 0.36) & (elev < 0.375))[..., None]
    img = np.where(shore, np.array((170, 160, 130), np.float32), img)
    img = np.where(water, np.array(PALETTE["water"], np.float32) * (0.9 + 0.2 * detail[..., None]), img)
    img *= (0.85 + 0.3 * detail[..., None]) * (0.94 + 0.12 * grain[..., None])
    return np.clip(img, 0, 255).astype(np.uint8)


def write_mosaic(
    path: Path,
    size: int = 2048,
    gsd: float = 0.5,
    seed: int = 0,
    crs: str | None = "EPSG:32633",
    origin: tuple[float, float] = (500000.0, 4500000.0),
    height: int | None = None,
    strip: int = 512,
    compress: str | None = "deflate",
    overwrite: bool = False,
) -> Path:
    """Write the procedural world as an RGB GeoTIFF, strip by strip.

    Args:
        path: the file.
        size: width in pixels (and height, unless ``height``).
        gsd: metres per pixel.
        seed: the world.
        crs: its CRS; None writes a GeoTIFF in a local metric frame, as for a game map.
        origin: ground coordinates of the north-west corner, metres.
        height: rows, when not square.
        strip: rows generated and written at a time.
        compress: GeoTIFF compression (None: none).
        overwrite: replace an existing file.

    Returns:
        The path.

    Raises:
        DatasetError: the file exists and ``overwrite`` is not given.
    """
    import rasterio
    from rasterio.transform import from_origin

    path = Path(path)
    refuse_existing(path, overwrite)
    height = size if height is None else height
    profile = {
        "driver": "GTiff",
        "width": size,
        "height": height,
        "count": 3,
        "dtype": "uint8",
        "transform": from_origin(origin[0], origin[1], gsd, gsd),
        "tiled": True,
        "blockxsize": 512,
        "blockysize": 512,
        "photometric": "RGB",
        "BIGTIFF": "IF_SAFER",
    }
    if crs is not None:
        profile["crs"] = crs
    if compress:
        profile["compress"] = compress
    with atomic_path(path) as tmp:
        with rasterio.Env(GDAL_PAM_ENABLED="NO"), rasterio.open(tmp, "w", **profile) as dst:
            for r0 in range(0, height, strip):
                h = min(strip, height - r0)
                for c0 in range(0, size, 4096):
                    w = min(4096, size - c0)
                    block = render_window(r0, c0, h, w, seed=seed, gsd=gsd)
                    dst.write(np.moveaxis(block, -1, 0), window=rasterio.windows.Window(c0, r0, w, h))
    return path
