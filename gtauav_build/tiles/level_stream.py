"""Streaming the levels of a pyramid band by band, in bounded memory.

A *chain* is a root level resampled from the source plus the coarser levels
derived from it by exact 2x2 area averaging (levels differ by exactly 2x, so
averaging a finer level equals averaging the source, up to uint8 rounding).
Levels finer than the source are roots of their own (interpolated from the
source, never derived). Roots are produced in bands of full-width rows; each
level keeps a rolling buffer of rows and cuts a row of tiles, for every
offset, as soon as the buffer holds it. So the source is read once per chain
and memory is a few bands per level, whatever the mosaic's size.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Callable, Iterator

import cv2
import numpy as np

from .grid import TileGrid
from .resample import halve, resample_window, source_span
from .source import Mosaic

# level columns resampled at once in the general (float) path
COLUMN_CHUNK = 2048
# the most source pixels one block reads (about 20 bytes each while resampled): about 330 MB
BLOCK_SOURCE_PIXELS = 1 << 24

# (zoom, offset, x, y, rgb uint8 (T, T, 3), alpha float32 (T, T) or None = all valid)
TileSink = Callable[[int, int, int, int, np.ndarray, np.ndarray | None], None]


def plan_chains(grid: TileGrid, mosaic: Mosaic, zooms: list[int]) -> list[list[int]]:
    """Group levels into chains that each read the mosaic once.

    Args:
        grid: the tile grid.
        mosaic: the source (its resolution decides which levels are resampled from it).
        zooms: the levels to cut.

    Returns:
        Chains, finest first: [[root, root-1, ..., lowest], [an upsampled root], ...]; each chain's coarser levels
        are reduced from its root.
    """
    finer, coarser = [], []
    for z in sorted(set(zooms), reverse=True):
        g = grid.gsd(z)
        (coarser if min(g / mosaic.res_x, g / mosaic.res_y) >= 1 - 1e-9 else finer).append(z)
    chains = [[z] for z in finer]
    if coarser:
        chains.append(list(range(coarser[0], coarser[-1] - 1, -1)))
    return chains


@dataclass
class LevelBuffer:
    """Rows of one level as they arrive, cut into tile rows for each offset."""

    zoom: int
    grid: TileGrid
    offsets: list[int]
    sink: TileSink | None
    row_range: tuple[int, int] | None = None  # only the tiles whose first row lies in [r0, r1) (tiles/stripes.py)
    rows: int = 0
    cols: int = 0
    start: int = 0  # level row of the buffer's first row
    rgb: np.ndarray | None = None
    alpha: np.ndarray | None = None
    next_y: dict[int, int] = field(default_factory=dict)
    stop_y: dict[int, int] = field(default_factory=dict)  # per offset: the tile row after the last one to cut
    counts: dict[int, tuple[int, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.rows, self.cols = self.grid.level_shape(self.zoom)
        self.counts = {o: self.grid.tile_counts(self.zoom, o) for o in self.offsets}
        t = self.grid.tile_size
        r0, r1 = self.row_range or (0, self.rows)
        self.start = r0  # the first row pushed is level row r0
        self.next_y = {o: max(0, -(-(r0 - o) // t)) for o in self.offsets}
        self.stop_y = {o: min(self.counts[o][1], max(0, -(-(r1 - o) // t))) for o in self.offsets}

    @property
    def done(self) -> bool:
        """Every tile row it is to cut has been cut (or it cuts none)."""
        return self.sink is None or all(self.next_y[o] >= self.stop_y[o] for o in self.offsets)

    @property
    def end(self) -> int:
        """The level row after the last one buffered."""
        return self.start + (0 if self.rgb is None else self.rgb.shape[0])

    def push(self, rgb: np.ndarray, alpha: np.ndarray | None) -> None:
        """Buffer level rows and cut every tile row they complete."""
        if self.sink is None:
            return
        rgb = rgb[:, : self.cols]
        alpha = None if alpha is None else alpha[:, : self.cols]
        if self.rgb is None or not len(self.rgb):
            self.rgb, self.alpha = rgb, alpha
        else:
            if alpha is not None or self.alpha is not None:
                old = self.alpha if self.alpha is not None else np.ones(self.rgb.shape[:2], np.float32)
                new = alpha if alpha is not None else np.ones(rgb.shape[:2], np.float32)
                self.alpha = np.concatenate([old, new])
            self.rgb = np.concatenate([self.rgb, rgb])
        self._cut()

    def _cut(self) -> None:
        t = self.grid.tile_size
        finished = self.end >= self.rows
        for o in self.offsets:
            nx = self.counts[o][0]
            while self.next_y[o] < self.stop_y[o] and (o + (self.next_y[o] + 1) * t <= self.end or finished):
                self._emit_row(o, self.next_y[o], nx)
                self.next_y[o] += 1
        keep_from = min(
            (o + self.next_y[o] * t for o in self.offsets if self.next_y[o] < self.stop_y[o]),
            default=self.end,
        )
        drop = max(0, keep_from - self.start)
        if drop:
            self.rgb = self.rgb[drop:]
            if self.alpha is not None:
                self.alpha = self.alpha[drop:]
            self.start += drop

    def _emit_row(self, o: int, y: int, nx: int) -> None:
        t = self.grid.tile_size
        r0 = o + y * t - self.start
        r1 = min(r0 + t, self.rgb.shape[0])
        c1 = min(o + nx * t, self.cols)
        rgb = np.zeros((t, nx * t, 3), np.uint8)
        rgb[: r1 - r0, : c1 - o] = self.rgb[r0:r1, o:c1]
        if self.alpha is None and r1 - r0 == t and c1 - o == nx * t:
            alpha = None
        else:
            alpha = np.zeros((t, nx * t), np.float32)
            alpha[: r1 - r0, : c1 - o] = 1.0 if self.alpha is None else self.alpha[r0:r1, o:c1]
        for x in range(nx):
            sl = slice(x * t, (x + 1) * t)
            self.sink(self.zoom, o, x, y, rgb[:, sl], None if alpha is None else alpha[:, sl])


def rational_scale(s: float, max_den: int = 64) -> tuple[int, int] | None:
    """(p, q) with s == p / q exactly (to 1e-12), or None."""
    f = Fraction(s).limit_denominator(max_den)
    return (f.numerator, f.denominator) if abs(float(f) - s) <= 1e-12 * max(1.0, s) else None


def _opencv_block(mosaic: Mosaic, r: int, n: int, c: int, m: int, pq: tuple[int, int]):
    """Level block [r, r+n) x [c, c+m) through cv2.resize when the scale p/q lines the block up with
    whole source pixels; None when it does not, or the window touches invalid pixels."""
    p, q = pq
    if r % q or c % q or n % q or m % q:
        return None
    if p >= q:  # area: output pixel j covers exactly [j*s, (j+1)*s) of the window
        src, valid = mosaic.read(r * p // q, (r + n) * p // q, c * p // q, (c + m) * p // q)
        if valid is not None:
            return None
        return cv2.resize(src, (m, n), interpolation=cv2.INTER_AREA), None
    # linear: a margin of p source pixels (q level pixels) keeps OpenCV's border handling out of the block
    src, valid = mosaic.read(r * p // q - p, (r + n) * p // q + p, c * p // q - p, (c + m) * p // q + p)
    if valid is not None:
        return None
    out = cv2.resize(src, (m + 2 * q, n + 2 * q), interpolation=cv2.INTER_LINEAR)
    return out[q : q + n, q : q + m], None


def root_bands(mosaic: Mosaic, grid: TileGrid, zoom: int, band_rows: int) -> Iterator[tuple]:
    """Full-width bands of a level resampled from the source, memory bounded whatever the scale.

    Args:
        mosaic: the source.
        grid: the tile grid.
        zoom: the level.
        band_rows: level rows per band.

    Yields:
        (rgb, alpha or None) per band; a band whose source window would pass BLOCK_SOURCE_PIXELS (a root level far
        coarser than the mosaic) is computed in smaller blocks with the same pixels.
    """
    rows = grid.level_shape(zoom)[0]
    for j in range(-(-rows // band_rows)):
        yield root_band(mosaic, grid, zoom, band_rows, j)


def root_band(mosaic: Mosaic, grid: TileGrid, zoom: int, band_rows: int, j: int) -> tuple:
    """Band ``j`` (level rows [j * band_rows, (j + 1) * band_rows)) of a level resampled from the source: the same
    pixels whichever process computes it, and whatever bands were computed before.

    Args:
        mosaic: the source.
        grid: the tile grid.
        zoom: the level.
        band_rows: level rows per band.
        j: the band.

    Returns:
        (rgb, alpha or None).
    """
    rows, cols = grid.level_shape(zoom)
    g = grid.gsd(zoom)
    sx, sy = g / mosaic.res_x, g / mosaic.res_y
    margin = 1 if min(sx, sy) < 1 else 0
    pq = rational_scale(sx) if abs(sx - sy) <= 1e-12 * sx else None
    r = j * band_rows
    n = min(band_rows, rows - r)
    step = _block_rows(n, sx, sy, pq[1] if pq else 1)
    return _join([_band(mosaic, rr, min(step, r + n - rr), cols, sx, sy, margin, pq)
                  for rr in range(r, r + n, step)], axis=0)


def chain_band_rows(tile_size: int, chain_length: int) -> int:
    """Root rows per band of a chain: at least a tile, and a multiple of 2^(levels - 1), so every band halves
    evenly down to the chain's last level (an odd band would be padded with an invalid row mid-level)."""
    unit = 2 ** (chain_length - 1)
    return -(-tile_size // unit) * unit


def _block_rows(n: int, sx: float, sy: float, q: int) -> int:
    """Level rows per block: ``n`` unless a block one level pixel wide would read more than
    BLOCK_SOURCE_PIXELS; a multiple of ``q`` (the scale's denominator), as OpenCV's exact path needs."""
    if (n * sy + 2) * (sx + 2) <= BLOCK_SOURCE_PIXELS:
        return n
    return _multiple(max(1, int(BLOCK_SOURCE_PIXELS // ((sy + 2) * (sx + 2)))), q)


def _multiple(k: int, q: int) -> int:
    return max(q, k - k % q) if k > q else k


def _band(mosaic: Mosaic, r: int, n: int, cols: int, sx: float, sy: float, margin: int, pq) -> tuple:
    """Level rows [r, r + n) across the full width, in column chunks."""
    s0, s1, start_y = source_span(r, n, sy, margin)
    whole = start_y == 0 and sx == sy and float(sx).is_integer() and margin == 0
    chunk = cols if whole else COLUMN_CHUNK
    if (n * sy + 2) * (chunk * sx + 2) > BLOCK_SOURCE_PIXELS:  # a root far coarser than the mosaic
        chunk = _multiple(max(1, int((BLOCK_SOURCE_PIXELS / (n * sy + 2) - 2) / sx)), pq[1] if pq else 1)
    parts = []
    for c in range(0, cols, chunk):
        m = min(chunk, cols - c)
        fast = _opencv_block(mosaic, r, n, c, m, pq) if pq is not None and not whole else None
        if fast is not None:
            parts.append(fast)
            continue
        c0, c1, start_x = source_span(c, m, sx, margin)
        src, valid = mosaic.read(s0, s1, c0, c1)
        parts.append(resample_window(src, valid, start_y, start_x, sy, sx, n, m))
    return _join(parts, axis=1)


def _join(parts: list[tuple], axis: int) -> tuple:
    """(rgb, alpha or None) blocks side by side (axis 1) or stacked (axis 0); alpha None means all valid."""
    if len(parts) == 1:
        return parts[0]
    rgb = np.concatenate([p[0] for p in parts], axis=axis)
    if all(p[1] is None for p in parts):
        return rgb, None
    return rgb, np.concatenate([p[1] if p[1] is not None else np.ones(p[0].shape[:2], np.float32) for p in parts],
                               axis=axis)


def prefetch(iterator: Iterator, depth: int = 1) -> Iterator:
    """Run ``iterator`` one step ahead in a thread (rasterio and numpy release the GIL)."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    sentinel = object()

    def worker():
        try:
            for item in iterator:
                if stop.is_set():
                    return
                q.put((True, item))
            q.put((True, sentinel))
        except BaseException as exc:  # handed to the consumer
            q.put((False, exc))

    thread = threading.Thread(target=worker, daemon=True)
    thread.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is sentinel:
                return
            yield item
    finally:
        stop.set()
        while thread.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                thread.join(0.01)


def stream_levels(
    mosaic: Mosaic,
    grid: TileGrid,
    zooms: list[int],
    offsets: list[int],
    sink: TileSink,
    on_band: Callable[[], None] | None = None,
) -> None:
    """Produce every tile of ``zooms`` x ``offsets``, reading the mosaic once per chain.

    Args:
        mosaic: the source.
        grid: the tile grid.
        zooms: the levels.
        offsets: the grid shifts, level pixels.
        sink: called as sink(zoom, offset, x, y, rgb, alpha) for each tile, padding included.
        on_band: called after each band is read (progress, tests).
    """
    wanted = set(zooms)
    for chain in plan_chains(grid, mosaic, zooms):
        buffers = [LevelBuffer(z, grid, offsets, sink if z in wanted else None) for z in chain]
        band_rows = chain_band_rows(grid.tile_size, len(chain))
        for rgb, alpha in prefetch(root_bands(mosaic, grid, chain[0], band_rows)):
            buffers[0].push(rgb, alpha)
            for buf in buffers[1:]:
                rgb, alpha = halve(rgb, alpha)
                buf.push(rgb, alpha)
            if on_band is not None:
                on_band()
