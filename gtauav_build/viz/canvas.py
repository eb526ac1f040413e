"""A mosaic picture stitched from a dataset's own tiles, with exact ground <-> pixel mapping.

Drawing is done with OpenCV (no anti-aliasing) so a picture's pixels can be
checked against the geometry: pixel (col, row) of the canvas covers ground
x0 + col * gsd .. and y0 - row * gsd .., as for a level raster.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..dataset import Dataset
from ..errors import DatasetError, UsageError
from ..tables.atomic import atomic_path


@dataclass
class Canvas:
    """A picture of a ground window: the BGR image, its north-west corner (x0, y0) and ground size per pixel."""
    image: np.ndarray  # BGR uint8
    x0: float
    y0: float
    gsd: float

    def to_px(self, x, y):
        """Ground coordinates to pixel coordinates of the picture."""
        return (np.asarray(x) - self.x0) / self.gsd, (self.y0 - np.asarray(y)) / self.gsd

    def polyline(self, xy: np.ndarray, colour, thickness: int = 2, closed: bool = True) -> None:
        """Draw a ground polyline on the picture.

        Args:
            xy: (n, 2) ground points, metres.
            colour: BGR.
            thickness: pixels.
            closed: join the last point to the first.
        """
        c, r = self.to_px(xy[:, 0], xy[:, 1])
        pts = np.round(np.stack([c, r], -1) * 16).astype(np.int32)  # 4 bits of sub-pixel precision
        cv2.polylines(self.image, [pts], closed, colour, thickness, cv2.LINE_8, shift=4)


def stitch(dataset: Path, zoom: int | None = None, bounds=None, max_side: int = 1600,
           map_name: str | None = None) -> Canvas:
    """A level raster stitched from its offset-0 tiles.

    Args:
        dataset: the tiled dataset.
        zoom: the level (default: the finest that fits ``max_side``).
        bounds: the ground box (default: the whole mosaic or map).
        max_side: the picture's longer side, pixels.
        map_name: the map, in a dataset of several.

    Returns:
        The Canvas (picture plus ground-to-pixel transform).
    """
    ds = Dataset.of(dataset)
    grid = ds.grid(map_name)
    cols = ["zoom", "offset", "x", "y", "path"] + (["map"] if map_name is not None else [])
    t = ds.read("tiles", cols).to_pylist()
    if map_name is not None:
        t = [r for r in t if r["map"] == map_name]
    zooms = sorted({r["zoom"] for r in t if r["offset"] == 0})
    if not zooms:
        raise DatasetError(f"{ds.path}: no offset-0 tiles to draw the map from")
    if bounds is None:
        bounds = grid.bounds
    minx, miny, maxx, maxy = bounds
    if zoom is None:  # the finest level that keeps the picture within max_side
        side = max(maxx - minx, maxy - miny)
        fits = [z for z in zooms if side / grid.gsd(z) <= max_side]
        zoom = max(fits) if fits else min(zooms)
    g = grid.gsd(zoom)
    ts = grid.tile_size
    c0, r0 = int(np.floor((minx - grid.origin_x) / g)), int(np.floor((grid.origin_y - maxy) / g))
    c1, r1 = int(np.ceil((maxx - grid.origin_x) / g)), int(np.ceil((grid.origin_y - miny) / g))
    img = np.full((r1 - r0, c1 - c0, 3), 40, np.uint8)
    for row in t:
        if row["zoom"] != zoom or row["offset"] != 0:
            continue
        tr0, tc0 = row["y"] * ts, row["x"] * ts
        if tr0 >= r1 or tr0 + ts <= r0 or tc0 >= c1 or tc0 + ts <= c0:
            continue
        tile = cv2.imread(str(ds.tile_image(row["path"])), cv2.IMREAD_COLOR)
        if tile is None:
            continue
        if tile.shape[:2] != (ts, ts):  # an imported tile stored at another size than the grid's
            tile = cv2.resize(tile, (ts, ts), interpolation=cv2.INTER_AREA if tile.shape[0] > ts else cv2.INTER_LINEAR)
        a0, a1 = max(tr0, r0), min(tr0 + ts, r1)
        b0, b1 = max(tc0, c0), min(tc0 + ts, c1)
        img[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0] = tile[a0 - tr0 : a1 - tr0, b0 - tc0 : b1 - tc0]
    return Canvas(img, grid.origin_x + c0 * g, grid.origin_y - r0 * g, g)


def nice_length(metres: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above ``metres``."""
    k = 10 ** np.floor(np.log10(metres))
    for m in (5, 2, 1):
        if m * k <= metres:
            return float(m * k)
    return float(k)


def scale_bar(canvas: Canvas) -> float:
    """Draw a scale bar of a round length; returns that length in metres."""
    h, w = canvas.image.shape[:2]
    length = nice_length(w * canvas.gsd / 5)
    px = int(round(length / canvas.gsd))
    x, y = 12, h - 14
    cv2.rectangle(canvas.image, (x - 6, y - 24), (x + px + 70, y + 8), (255, 255, 255), -1)
    cv2.line(canvas.image, (x, y), (x + px, y), (0, 0, 0), 3)
    for xx in (x, x + px):
        cv2.line(canvas.image, (xx, y - 6), (xx, y + 4), (0, 0, 0), 2)
    label = f"{length:g} m" if length < 1000 else f"{length / 1000:g} km"
    cv2.putText(canvas.image, label, (x + px + 6, y + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return length


def legend(canvas: Canvas, entries: list[tuple[str, tuple]]) -> None:
    """Draw a legend of (label, colour) entries in the top-left corner."""
    x, y = 10, 10
    w = 16 + 9 * max(len(t) for t, _ in entries)
    cv2.rectangle(canvas.image, (x, y), (x + w + 24, y + 8 + 20 * len(entries)), (255, 255, 255), -1)
    for i, (text, colour) in enumerate(entries):
        yy = y + 16 + 20 * i
        cv2.line(canvas.image, (x + 6, yy - 4), (x + 24, yy - 4), colour, 3)
        cv2.putText(canvas.image, text, (x + 30, yy), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)


def save_png(path: Path, image: np.ndarray) -> None:
    """Write an RGB image as PNG, atomically (a name of another kind, x.txt or x.parquet, is refused in one line:
    OpenCV picks its writer by the suffix)."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise UsageError(f"--out {path}: the picture is written as PNG; give a name ending in .png")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise DatasetError(f"{path}: cannot write the picture")
