"""Footprint/tile pairs by IoU at every zoom and offset, without scanning all tiles.

For each (zoom, offset) grid the candidate tiles of a footprint are the grid
cells under its bounding box (grid arithmetic, no spatial index needed). Two
bounds discard most candidates before any geometry:
- IoU <= min(A_f, A_t) / max(A_f, A_t): a level whose tiles are far larger or
  smaller than the footprint cannot reach the threshold at all;
- IoU <= I / (A_f + A_t - I) with I = min(area(bbox(F) n T), A_f, A_t).
The survivors get the exact IoU (pairing/iou.py), computed in cache-sized chunks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..tiles.grid import TileGrid
from .iou import quad_box_iou

CHUNK = 8192


@dataclass
class TileIndex:
    """The written tiles of a dataset as arrays, with a dense (zoom, offset) -> [y, x] lookup."""

    grid: TileGrid
    zoom: np.ndarray
    offset: np.ndarray
    x: np.ndarray
    y: np.ndarray
    bounds: np.ndarray  # (T, 4) minx, miny, maxx, maxy

    def __post_init__(self) -> None:
        self.lookup: dict[tuple[int, int], np.ndarray] = {}
        for z, o in sorted(set(zip(self.zoom.tolist(), self.offset.tolist()))):
            nx, ny = self.grid.tile_counts(z, o)
            table = np.full((max(ny, 1), max(nx, 1)), -1, dtype=np.int64)
            sel = np.flatnonzero((self.zoom == z) & (self.offset == o))
            table[self.y[sel], self.x[sel]] = sel
            self.lookup[(z, o)] = table



@dataclass
class PairArrays:
    """Pairs as parallel arrays: query row, tile row, IoU (sorted by query, then IoU descending)."""
    query: np.ndarray  # index into the footprints
    tile: np.ndarray  # index into the TileIndex
    iou: np.ndarray
    candidates: int  # pairs that reached the exact IoU


def _expand_ranges(x0, x1, y0, y1):
    """All (row, x, y) for inclusive index ranges per row, vectorised."""
    nx = np.maximum(x1 - x0 + 1, 0)
    ny = np.maximum(y1 - y0 + 1, 0)
    counts = nx * ny
    row = np.repeat(np.arange(len(x0)), counts)
    start = np.cumsum(counts) - counts
    k = np.arange(counts.sum()) - np.repeat(start, counts)
    nxr = np.repeat(nx, counts)
    return row, np.repeat(x0, counts) + k % np.maximum(nxr, 1), np.repeat(y0, counts) + k // np.maximum(nxr, 1)


def pair_footprints(
    corners: np.ndarray, areas: np.ndarray, tiles: TileIndex, semi: float, zooms: list[int] | None = None
) -> PairArrays:
    """Every (footprint, tile) pair with IoU > semi.

    Args:
        corners: (N, 4, 2) footprints, metres.
        areas: (N,) their areas.
        tiles: the TileIndex of one map.
        semi: the IoU a pair must pass.
        zooms: only tiles of these levels (None: all).

    Returns:
        PairArrays (query row, tile row, IoU, candidates tested).
    """
    grid = tiles.grid
    bb = np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=1)  # minx, miny, maxx, maxy
    out_q, out_t, out_iou = [], [], []
    n_candidates = 0
    for (zoom, offset), table in tiles.lookup.items():
        if zooms is not None and zoom not in zooms:
            continue
        a_t = grid.tile_span(zoom) ** 2
        ratio = np.minimum(areas, a_t) / np.maximum(areas, a_t)
        q = np.flatnonzero(ratio > semi)
        if not len(q):
            continue
        x0, y0 = grid.tiles_for_points(zoom, offset, bb[q, 0], bb[q, 3])
        x1, y1 = grid.tiles_for_points(zoom, offset, bb[q, 2], bb[q, 1])
        ny, nx = table.shape
        x0, x1 = np.clip(x0, 0, nx - 1), np.clip(x1, 0, nx - 1)
        y0, y1 = np.clip(y0, 0, ny - 1), np.clip(y1, 0, ny - 1)
        # a footprint off the grid is clipped to an edge cell; its bbox bound below is 0
        row, cx, cy = _expand_ranges(x0, x1, y0, y1)
        t = table[cy, cx]
        keep = t >= 0
        qi, ti = q[row[keep]], t[keep]
        if not len(qi):
            continue
        tb = tiles.bounds[ti]
        fb = bb[qi]
        ix = np.clip(np.minimum(tb[:, 2], fb[:, 2]) - np.maximum(tb[:, 0], fb[:, 0]), 0, None)
        iy = np.clip(np.minimum(tb[:, 3], fb[:, 3]) - np.maximum(tb[:, 1], fb[:, 1]), 0, None)
        inter_ub = np.minimum(np.minimum(ix * iy, areas[qi]), a_t)
        iou_ub = inter_ub / (areas[qi] + a_t - inter_ub)
        keep = iou_ub > semi
        qi, ti = qi[keep], ti[keep]
        n_candidates += len(qi)
        for s in range(0, len(qi), CHUNK):
            qs, ts = qi[s : s + CHUNK], ti[s : s + CHUNK]
            iou = quad_box_iou(corners[qs], areas[qs], tiles.bounds[ts])
            good = iou > semi
            out_q.append(qs[good])
            out_t.append(ts[good])
            out_iou.append(iou[good])
    if not out_q:
        empty = np.zeros(0, np.int64)
        return PairArrays(empty, empty, np.zeros(0), n_candidates)
    query = np.concatenate(out_q)
    tile = np.concatenate(out_t)
    iou = np.concatenate(out_iou)
    order = np.lexsort((tile, -iou, query))  # by query, best IoU first, then tile: deterministic
    return PairArrays(query[order], tile[order], iou[order], n_candidates)
