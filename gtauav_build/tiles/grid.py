"""Tile grid arithmetic: tile <-> ground bounds, in the dataset CRS (metres).

Conventions (GTA-UAV's):
- Level z splits the level-0 extent (the mosaic's longer side, metres) into
  2**z tiles of ``tile_size`` pixels, so ``gsd(z) = extent / (tile_size * 2**z)``
  and adjacent levels differ by exactly 2x in ground resolution.
- The grid origin is the mosaic's north-west corner. Column x counts east,
  row y counts south.
- An offset grid is shifted by ``offset`` level pixels east and south: tile
  (x, y) covers level pixels [x*T + offset, (x+1)*T + offset) in both axes.
  Indices start at 0, so the strip west/north of the first offset tile is
  covered only by the offset-0 grid.

Edge rule: a tile owns its west and north edges, not its east and south
edges (pixel-index intervals are half-open). So ``tile_for_point`` of a
tile's (minx, maxy) corner is that tile, and of its (maxx, miny) corner the
next tile south-east.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class TileBounds:
    """Ground bounds of one tile in the dataset CRS, metres."""

    minx: float
    miny: float
    maxx: float
    maxy: float

    @property
    def center(self) -> tuple[float, float]:
        """The tile's centre (x, y), metres."""
        return ((self.minx + self.maxx) / 2, (self.miny + self.maxy) / 2)


@dataclass(frozen=True)
class TileGrid:
    """The pyramid's grid.

    origin_x, origin_y: north-west corner of the mosaic (metres).
    width_m, height_m: ground extent of the mosaic (metres).
    tile_size: tile side in pixels.
    """

    origin_x: float
    origin_y: float
    width_m: float
    height_m: float
    tile_size: int = 256

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(minx, miny, maxx, maxy) of the mosaic, metres."""
        return (self.origin_x, self.origin_y - self.height_m, self.origin_x + self.width_m, self.origin_y)

    @property
    def extent(self) -> float:
        """Level-0 extent: the longer side of the mosaic, metres."""
        return max(self.width_m, self.height_m)

    def gsd(self, zoom: int) -> float:
        """Ground size of one tile pixel at ``zoom``, metres."""
        return self.extent / (self.tile_size * 2**zoom)

    def tile_span(self, zoom: int) -> float:
        """Ground side of one tile at ``zoom``, metres."""
        return self.extent / 2**zoom

    def level_shape(self, zoom: int) -> tuple[int, int]:
        """(rows, cols) of the level raster that covers the mosaic."""
        g = self.gsd(zoom)
        # a hair of tolerance so an exact multiple does not round up to one more pixel
        rows = math.ceil(self.height_m / g - 1e-9)
        cols = math.ceil(self.width_m / g - 1e-9)
        return rows, cols

    def tile_counts(self, zoom: int, offset: int = 0) -> tuple[int, int]:
        """(columns, rows) of tiles at ``zoom`` and ``offset`` that touch the mosaic."""
        rows, cols = self.level_shape(zoom)
        t = self.tile_size
        return max(0, math.ceil((cols - offset) / t)), max(0, math.ceil((rows - offset) / t))

    def tile_bounds(self, zoom: int, offset: int, x: int, y: int) -> TileBounds:
        """Ground bounds of one tile.

        Args:
            zoom: the level.
            offset: the grid's shift in level pixels (east and south).
            x, y: the tile's column from west and row from north.

        Returns:
            TileBounds in metres of the grid's CRS.
        """
        minx, miny, maxx, maxy = self.tile_bounds_array(zoom, offset, np.asarray(x), np.asarray(y))
        return TileBounds(float(minx), float(miny), float(maxx), float(maxy))

    def tile_bounds_array(self, zoom: int, offset: int, x, y):
        """Vectorised :meth:`tile_bounds`.

        Args:
            zoom, offset: the level and grid shift.
            x, y: arrays of tile columns and rows.

        Returns:
            Arrays (minx, miny, maxx, maxy), metres.
        """
        g = self.gsd(zoom)
        t = self.tile_size
        x = np.asarray(x, dtype=np.int64)
        y = np.asarray(y, dtype=np.int64)
        minx = self.origin_x + (x * t + offset) * g
        maxx = self.origin_x + ((x + 1) * t + offset) * g
        maxy = self.origin_y - (y * t + offset) * g
        miny = self.origin_y - ((y + 1) * t + offset) * g
        return minx, miny, maxx, maxy

    def tile_for_point(self, zoom: int, offset: int, px: float, py: float) -> tuple[int, int]:
        """The tile at ``zoom``/``offset`` that contains a point (edge rule above).

        Args:
            zoom, offset: the level and grid shift.
            px, py: the point, metres.

        Returns:
            (x, y) of the tile; negative or past the last tile for points off the mosaic.
        """
        xs, ys = self.tiles_for_points(zoom, offset, np.asarray([px]), np.asarray([py]))
        return int(xs[0]), int(ys[0])

    def tiles_for_points(self, zoom: int, offset: int, px, py):
        """Vectorised :meth:`tile_for_point`, exactly consistent with :meth:`tile_bounds_array`.

        Args:
            zoom, offset: the level and grid shift.
            px, py: arrays of points, metres.

        Returns:
            Arrays (x, y) of tile indices.
        """
        g = self.gsd(zoom)
        t = self.tile_size
        px = np.asarray(px, dtype=np.float64)
        py = np.asarray(py, dtype=np.float64)
        x = np.floor(((px - self.origin_x) / g - offset) / t).astype(np.int64)
        y = np.floor(((self.origin_y - py) / g - offset) / t).astype(np.int64)
        # repair floating-point rounding at exact edges so both directions agree
        minx, _, maxx, _ = self.tile_bounds_array(zoom, offset, x, 0)
        x = x - (px < minx) + (px >= maxx)
        _, miny, _, maxy = self.tile_bounds_array(zoom, offset, 0, y)
        y = y - (py > maxy) + (py <= miny)
        return x, y

    def to_dict(self) -> dict:
        """The grid as dataset.json records it."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TileGrid":
        """A grid from its dataset.json record."""
        return cls(**{k: d[k] for k in ("origin_x", "origin_y", "width_m", "height_m", "tile_size")})


def tile_name(zoom: int, offset: int, x: int, y: int, ext: str) -> str:
    """A tile's file name in GTA-UAV's naming.

    Args:
        zoom, offset, x, y: the tile's level, grid shift, column and row.
        ext: the file extension without the dot.

    Returns:
        "{zoom}_{offset}_{x}_{y}.{ext}".
    """
    return f"{zoom}_{offset}_{x}_{y}.{ext}"


TILE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp")


def tile_name_scheme(name: str) -> str | None:
    """'zoom_offset_x_y' for {zoom}_{offset}_{x}_{y}.ext, 'zoom_x_y' for GTA-UAV's older {zoom}_{x}_{y}.ext
    (offset 0), None for anything else (the extension must be an image's)."""
    base = name.rsplit("/", 1)[-1]
    stem, dot, ext = base.partition(".")
    parts = stem.split("_")
    if not dot or f".{ext.lower()}" not in TILE_SUFFIXES or not all(p.isdigit() for p in parts):
        return None
    return {4: "zoom_offset_x_y", 3: "zoom_x_y"}.get(len(parts))


def parse_tile_name(name: str, allow_short: bool = False) -> tuple[int, int, int, int]:
    """Inverse of :func:`tile_name` (the extension is ignored): (zoom, offset, x, y).

    ``allow_short`` also reads GTA-UAV's older {zoom}_{x}_{y} names, as offset 0.
    """
    stem = name.rsplit("/", 1)[-1].split(".", 1)[0]
    parts = stem.split("_")
    if not all(p.lstrip("-").isdigit() for p in parts) or len(parts) not in ((3, 4) if allow_short else (4,)):
        want = "{zoom}_{offset}_{x}_{y} or {zoom}_{x}_{y}" if allow_short else "{zoom}_{offset}_{x}_{y}.ext"
        raise ValueError(f"tile name {name!r} is not {want}")
    if len(parts) == 3:
        z, x, y = (int(p) for p in parts)
        return z, 0, x, y
    z, o, x, y = (int(p) for p in parts)
    return z, o, x, y
