"""Tile levels from the footprints the poses imply (`gtauav tile --zooms auto --poses P`).

A footprint of area A can be a positive (IoU > pos) only of a tile whose area
lies within a factor pos of A (IoU <= min(A, A_t) / max(A, A_t)), and only
where a tile of one of the grids (one per offset) sits close enough over it.
So the rule is measured, not guessed: for every level whose tile area could
qualify, the exact IoU of each footprint with the tiles of every given offset
is computed (pairing's own pair_footprints, on the whole grid as if every tile
were written), and levels are chosen greedily, each time the one that gives a
positive to the most poses still without one, until every pose that can have
one has one. The answer is the contiguous range from the finest to the
coarsest level chosen (the levels in between add semi-positives and scales to
train on). Poses no level serves with these offsets are named, and the
offsets that would serve them are suggested.

Only poses whose footprint lies wholly on the mosaic are counted: a footprint
that leaves the map may miss its tiles for that reason alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..geo.camera import Intrinsics, resolve_intrinsics
from ..geo.crs import lonlat_to_dataset
from ..geo.footprint import footprints
from ..tables.labels import Thresholds
from ..tiles.grid import TileGrid
from .iou import polygon_area
from .pairs import TileIndex, pair_footprints
from .poses import load_poses

MAX_GRID_TILES = 4_000_000  # a level with more grid cells than this (all offsets) is not tried


@dataclass
class LevelChoice:
    """The levels chosen and what each gives: poses with a positive per level, poses left without."""

    zooms: list[int]
    poses: int  # poses whose footprint lies wholly on the mosaic
    served: dict[int, int] = field(default_factory=dict)  # level -> poses with a positive there
    unserved: list[str] = field(default_factory=list)  # images of poses no level serves with these offsets
    off_map: int = 0  # poses refused, or whose footprint leaves the mosaic
    suggestion: list[int] | None = None  # offsets that would serve more poses, when some are unserved

    def lines(self) -> list[str]:
        """The choice as gtauav tile logs it."""
        out = [f"--zooms auto: {level_span(self.zooms)} for {self.poses} poses on the map"
               + (f" ({self.off_map} off it or unusable, not counted)" if self.off_map else "")]
        out.append("  poses with a positive: " + ", ".join(f"z{z} {n}" for z, n in sorted(self.served.items())))
        if self.unserved:
            out.append(f"  {len(self.unserved)} pose(s) get no positive at any level with these offsets, e.g. "
                       + ", ".join(self.unserved[:5])
                       + (f"; offsets {' '.join(f'--offset {o}' for o in self.suggestion)} would serve them"
                          if self.suggestion else ""))
        return out


def level_span(zooms: list[int], named: bool = True) -> str:
    """'level 2' or 'levels 3-5'; unnamed, '2' or '3-5' as --zooms takes them."""
    span = str(zooms[0]) if len(zooms) == 1 else f"{zooms[0]}-{zooms[-1]}"
    return f"{'level' if len(zooms) == 1 else 'levels'} {span}" if named else span


def footprints_on_map(poses_path, grid: TileGrid, crs_wkt: str | None):
    """The poses whose footprint lies wholly on the mosaic.

    Args:
        poses_path: the pose file.
        grid: the mosaic's tile grid.
        crs_wkt: its CRS (for lat/lon poses).

    Returns:
        ((corners (n, 4, 2), areas (n,), images (n,)), the number of other poses).
    """
    p = load_poses(poses_path)
    ok = p.ok.copy()
    if p.lat is not None:
        if crs_wkt is None:
            raise InputError(f"{poses_path}: lat/lon poses need a georeferenced mosaic (this one has no CRS)")
        p.x[ok], p.y[ok] = lonlat_to_dataset(p.lon[ok], p.lat[ok], crs_wkt, str(poses_path))
    fx, fy, cx, cy = resolve_intrinsics(p.fx, p.fy, p.cx, p.cy, p.hfov, p.vfov, p.width, p.height)
    rows = np.flatnonzero(ok)
    fp = footprints(p.x[rows], p.y[rows], p.alt[rows], p.roll[rows], p.pitch[rows], p.yaw[rows],
                    Intrinsics(fx[rows], fy[rows], cx[rows], cy[rows], p.width[rows], p.height[rows]), 10000.0)
    minx, miny, maxx, maxy = grid.bounds
    c = fp.corners
    inside = fp.ok & (c[..., 0] >= minx).all(1) & (c[..., 0] <= maxx).all(1) & (c[..., 1] >= miny).all(1) \
        & (c[..., 1] <= maxy).all(1)
    keep = rows[inside]
    return c[inside], np.abs(polygon_area(c[inside])), p.image[keep].astype(str), len(p) - len(keep)


def _full_index(grid: TileGrid, zoom: int, offsets: list[int]) -> TileIndex | None:
    """Every cell of the level's grids, as if each tile were written; None when there are too many."""
    parts = []
    for o in offsets:
        nx, ny = grid.tile_counts(zoom, o)
        if nx * ny * len(offsets) > MAX_GRID_TILES:
            return None
        yy, xx = np.divmod(np.arange(nx * ny), nx)
        parts.append((np.full(nx * ny, o), xx, yy))
    bounds = np.concatenate([np.stack(grid.tile_bounds_array(zoom, o, x, y), -1) for o, x, y in parts])
    off, x, y = (np.concatenate(k) for k in zip(*parts))
    return TileIndex(grid, np.full(len(x), zoom), off, x, y, bounds)


def positives_by_level(corners, areas, grid: TileGrid, offsets: list[int], pos: float) -> dict[int, np.ndarray]:
    """Which footprints have a positive tile at each level that can give one.

    Args:
        corners: (n, 4, 2) footprints.
        areas: (n,) their areas.
        grid: the tile grid.
        offsets: the grid shifts the tiling will use.
        pos: the positive IoU threshold.

    Returns:
        Level -> boolean (n,): whether the footprint has a tile with IoU > pos there.
    """
    out = {}
    if not len(areas):
        return out
    for z in range(0, 25):
        a_t = grid.tile_span(z) ** 2
        if a_t < pos * areas.min():
            break  # finer levels only get smaller
        if a_t > areas.max() / pos:
            continue
        index = _full_index(grid, z, offsets)
        if index is None:
            break
        found = pair_footprints(corners, areas, index, pos)
        hit = np.zeros(len(areas), bool)
        hit[found.query] = True
        out[z] = hit
    return out


def choose_zooms(poses_path, grid: TileGrid, crs_wkt: str | None, offsets: list[int],
                 pos: float = Thresholds.pos, on_map: tuple | None = None) -> LevelChoice:
    """The levels at which every pose on the map gets a positive at ``pos`` (module docstring).

    Args:
        poses_path: the pose file.
        grid: the mosaic's tile grid.
        crs_wkt: its CRS.
        offsets: the grid shifts the tiling will use.
        pos: the positive IoU threshold.
        on_map: what :func:`footprints_on_map` returned, when the caller has it already.

    Returns:
        The LevelChoice (levels, and the share of poses with a positive).

    Raises:
        InputError: no pose's footprint lies on the mosaic.
    """
    corners, areas, images, off_map = on_map or footprints_on_map(poses_path, grid, crs_wkt)
    if not len(areas):
        raise InputError(f"{poses_path}: no pose's footprint lies wholly on the mosaic; check the poses' positions "
                         "and camera, or give --zooms")
    hits = positives_by_level(corners, areas, grid, offsets, pos)
    chosen, covered = _greedy(hits, len(areas))
    if not chosen:  # nothing reaches the threshold: the level whose tiles are nearest the footprints in size
        z = int(np.argmin([abs(np.log(grid.tile_span(k) ** 2 / np.median(areas))) for k in range(25)]))
        chosen = [z]
    zooms = list(range(min(chosen), max(chosen) + 1))
    served = {z: int(hits[z].sum()) if z in hits else 0 for z in zooms}
    unserved = images[~covered].tolist()
    suggestion = None
    if unserved:
        finer = sorted({*offsets, *recommended_offsets(grid.tile_size)})
        _, better = _greedy(positives_by_level(corners, areas, grid, finer, pos), len(areas))
        if better.sum() > covered.sum():
            suggestion = finer
    return LevelChoice(zooms, len(areas), served, unserved, off_map, suggestion)


def _greedy(hits: dict[int, np.ndarray], n: int) -> tuple[list[int], np.ndarray]:
    """Levels chosen one by one, each serving the most poses not yet served; and which poses are served."""
    covered = np.zeros(n, bool)
    chosen: list[int] = []
    while True:
        gain = {z: int((h & ~covered).sum()) for z, h in hits.items() if z not in chosen}
        if not gain or max(gain.values()) == 0:
            return chosen, covered
        z = max(gain, key=lambda k: (gain[k], -k))
        chosen.append(z)
        covered |= hits[z]


def recommended_offsets(tile_size: int) -> list[int]:
    """The grids --zooms auto cuts when no --offset is given: 0, T/4, T/2 and 3T/4 (docs/tiling.md)."""
    return [k * tile_size // 4 for k in range(4)]


def advise_zooms(poses_path, grid: TileGrid, crs_wkt: str | None, offsets: list[int], pos: float,
                 zooms: list[int] | None, log) -> list[int]:
    """`gtauav tile --poses`: the levels to cut.

    Args:
        poses_path, grid, crs_wkt, offsets, pos: as :func:`choose_zooms`.
        zooms: None (--zooms auto) takes :func:`choose_zooms`' levels and logs why; explicit levels are kept, with
            a warning naming a better choice (levels, and offsets where those help) when they give fewer poses a
            positive.
        log: the logger to write to.

    Returns:
        The levels.
    """
    if zooms is None:
        choice = choose_zooms(poses_path, grid, crs_wkt, offsets, pos)
        for line in choice.lines():
            log.info(line)
        return choice.zooms
    on_map = footprints_on_map(poses_path, grid, crs_wkt)
    corners, areas = on_map[0], on_map[1]
    hits = positives_by_level(corners, areas, grid, offsets, pos)
    given = np.zeros(len(areas), bool)
    for z in zooms:
        given |= hits.get(z, False)
    wider = sorted({*offsets, *recommended_offsets(grid.tile_size)})
    best = choose_zooms(poses_path, grid, crs_wkt, wider, pos, on_map)
    served = best.poses - len(best.unserved)
    if given.sum() < served:
        extra = "" if wider == sorted(set(offsets)) else " with " + " ".join(f"--offset {o}" for o in wider)
        log.warning(f"--zooms {','.join(map(str, zooms))}: {int(given.sum())} of {best.poses} poses get a positive "
                    f"(IoU > {pos:g}); --zooms {level_span(best.zooms, named=False)}{extra} gives {served} "
                    "(--zooms auto picks it)")
    return zooms
