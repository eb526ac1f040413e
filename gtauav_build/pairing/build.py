"""`gtauav pair`: poses -> footprints -> pairs -> split -> tables.

Outputs (docs/formats.md): queries.parquet, pairs.parquet, rejects.parquet
and the "pairing" section of dataset.json. The section is marked
"in-progress" before the tables are replaced and "complete" after, so a
reader can tell a finished set from an interrupted one; each table is itself
written atomically.
"""

from __future__ import annotations

import re
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import shapely

from ..dataset import Dataset
from ..errors import DatasetError, InputError, UsageError
from ..geo.camera import Intrinsics, resolve_intrinsics
from ..geo.crs import dataset_to_lonlat, lonlat_to_dataset
from ..geo.footprint import CORNER_NAMES, EDGE_SAMPLES, TerrainFootprints, corner_polygons, footprints, terrain_footprints
from ..geo.terrain import ALT_REFS, open_dem
from ..log import get_logger
from ..tables.format import TABLES, write_dataset_table
from ..tables.geoparquet import encode_geometry, read_table
from ..tables.labels import LABELS, POSITIVE, SEMIPOSITIVE, Thresholds
from ..tables.lock import locked
from ..tables.manifest import begin_section, commit_section
from ..tables.renders import read_records, view_mismatch
from ..tiles.maps import MapInfo
from . import splits
from .iou import polygon_area
from .pairs import PairArrays, TileIndex, pair_footprints
from .poses import CameraDefaults, Poses, load_poses

log = get_logger("pair")
PAIR_BLOCK = 1 << 17  # footprints paired (and polygons made) at a time: bounded memory, the same pairs


@dataclass
class PairOptions:
    """`gtauav pair`'s settings (docs/formats.md); the manifest records them."""
    pos: float = Thresholds.pos
    semi: float = Thresholds.semi
    zooms: list[int] | None = None
    split: str = "same-area"
    test_fraction: float = 0.2
    test_region: Path | None = None
    test_maps: list[str] | None = None
    seed: int = 0
    max_range: float = 10000.0
    min_in_map: float = 0.5  # share of a footprint's area that must lie on its map
    strict: bool = False
    drop_flagged: bool = False
    camera: CameraDefaults = field(default_factory=CameraDefaults)
    dem: Path | None = None  # footprints on this terrain (geo/terrain.py) instead of flat ground
    alt_ref: str = "agl"  # the altitude reference of rows without an alt_ref column

    def validate(self) -> None:
        """Refuse option values pairing cannot use, with the flag named."""
        Thresholds(self.pos, self.semi).check()
        if self.split not in ("same-area", "cross-area"):
            raise UsageError(f"--split {self.split!r}: choose same-area or cross-area")
        if self.test_region is not None and self.split != "cross-area":
            raise UsageError("--test-region needs --split cross-area")
        if self.test_maps is not None and self.split != "cross-area":
            raise UsageError("--test-maps needs --split cross-area")
        if self.test_maps is not None and self.test_region is not None:
            raise UsageError("give --test-region (single-map datasets) or --test-maps (multi-map ones), not both")
        if not 0.0 <= self.min_in_map <= 1.0:
            raise UsageError(f"--min-in-map {self.min_in_map}: must lie in 0..1")
        if self.max_range <= 0:
            raise UsageError(f"--max-range {self.max_range}: must be positive (metres)")
        if self.alt_ref not in ALT_REFS:
            raise UsageError(f"--alt-ref {self.alt_ref!r}: choose {', '.join(ALT_REFS)}")

    def record(self, poses: Path) -> dict:
        """The options as dataset.json records them; a rerun with other values needs --overwrite."""
        return {
            "poses": str(poses),
            "pos": self.pos,
            "semi": self.semi,
            "zooms": self.zooms,
            "split": self.split,
            "test_fraction": self.test_fraction if self.split == "same-area" else None,
            "test_region": str(self.test_region) if self.test_region else None,
            "test_maps": self.test_maps,
            "seed": self.seed,
            "max_range": self.max_range,
            "min_in_map": self.min_in_map,
            "drop_flagged": self.drop_flagged,
            "camera_defaults": vars(self.camera),
            # only when used, so datasets paired before terrain existed keep their record
            **({"dem": str(self.dem)} if self.dem else {}),
            **({"alt_ref": self.alt_ref} if self.alt_ref != "agl" else {}),
        }


@dataclass
class PairSummary:
    """What a pairing run did: rows in and refused (by reason), pairs by label and level, queries per split."""
    queries_in: int
    accepted: int
    refused: Counter
    refused_examples: dict[str, list[str]]  # reason kind -> up to 3 "image: reason" lines
    pairs_by_label_zoom: Counter
    without_positive: dict[str, int]
    per_split: dict[str, int]
    dropped_cross_boundary: int
    seconds: float
    stage_seconds: dict[str, float]

    def lines(self) -> list[str]:
        """The summary gtauav pair logs."""
        out = [f"{self.queries_in} poses in, {self.accepted} accepted, {sum(self.refused.values())} refused"]
        for reason, n in self.refused.most_common():
            out.append(f"  refused {n}: {reason}")
            out.extend(f"    {example}" for example in self.refused_examples.get(reason, []))
        zooms = sorted({z for _, z in self.pairs_by_label_zoom})
        for label in ("positive", "semipositive"):
            per = ", ".join(f"z{z}: {self.pairs_by_label_zoom[(label, z)]}" for z in zooms)
            total = sum(self.pairs_by_label_zoom[(label, z)] for z in zooms)
            out.append(f"{label} pairs: {total} ({per})")
        for split, n in self.per_split.items():
            out.append(f"{split}: {n} queries, {self.without_positive.get(split, 0)} without any positive")
        if self.dropped_cross_boundary:
            out.append(f"cross-area: dropped {self.dropped_cross_boundary} train pairs with test-area tiles")
        out.append(f"{self.seconds:.2f} s")
        return out


@dataclass
class TileGroup:
    """The tiles of one map: its CRS and grid, a TileIndex, and their rows in the tile table."""

    info: MapInfo
    index: TileIndex
    rows: np.ndarray


def load_tile_groups(dataset, exclude: set | None = None) -> tuple[list[TileGroup], dict, object]:
    """One TileGroup per map (one for a single-map dataset), the manifest, and the tile table."""
    ds = Dataset.of(dataset)
    manifest = ds.manifest
    if ds.section("tiles").get("status") != "complete":
        raise DatasetError(f"{ds.path}: tiling is missing or unfinished; run `gtauav tile MOSAIC {ds.path}` first")
    maps = ds.maps()
    needed = ["tile_id", "zoom", "offset", "x", "y", "minx", "miny", "maxx", "maxy"] + (["map"] if ds.is_multi_map else [])
    table = read_table(ds.table_path("tiles"), needed, "tile index")
    if exclude:
        table = table.filter(pc.invert(pc.is_in(table.column("tile_id"), value_set=pa.array(sorted(exclude)))))
    cols = {c: table.column(c).to_numpy() for c in ("zoom", "offset", "x", "y", "minx", "miny", "maxx", "maxy")}
    group = map_numbers(table.column("map").to_pylist() if ds.is_multi_map else None, maps, table.num_rows)
    groups = []
    for k, info in enumerate(maps):
        rows = np.flatnonzero(group == k)
        index = TileIndex(
            info.grid,
            *(cols[c][rows].astype(np.int64) for c in ("zoom", "offset", "x", "y")),
            np.stack([cols[c][rows] for c in ("minx", "miny", "maxx", "maxy")], -1),
        )
        groups.append(TileGroup(info, index, rows))
    return groups, manifest, table


def map_numbers(names, maps: list[MapInfo], n: int) -> np.ndarray:
    """Each row's map as its number in ``maps``.

    Args:
        names: each row's map name, or None when the dataset has one map.
        maps: the dataset's maps, in order.
        n: the number of rows.

    Returns:
        (n,) int64: the map's index, -1 where the name is not one of the maps.
    """
    if names is None:
        return np.zeros(n, np.int64)
    number = {m.name: k for k, m in enumerate(maps)}
    return np.array([number.get(v, -1) for v in names], dtype=np.int64).reshape(n)


def load_tile_index(dataset: Path, exclude: set | None = None) -> tuple[TileIndex, dict, object]:
    """The TileIndex of a single-map dataset."""
    groups, manifest, table = load_tile_groups(dataset, exclude)
    if len(groups) != 1:
        raise DatasetError(f"{dataset}: holds {len(groups)} maps; use load_tile_groups")
    return groups[0].index, manifest, table


@dataclass
class _Run:
    """One pairing run: the dataset and its maps, the tile table, the options and the pose file."""

    ds: Dataset
    options: PairOptions
    groups: list[TileGroup]
    tile_table: object
    tiles: "_TileColumns"
    poses_path: Path
    terrains: list | None = None  # per map, with --dem

    @property
    def multi(self) -> bool:
        """A dataset of several maps (each query names its map)."""
        return self.ds.is_multi_map

    @property
    def names(self) -> list[str | None]:
        """The maps' names, in their numbers' order."""
        return [g.info.name for g in self.groups]


def _assign_maps(poses: Poses, run: _Run) -> None:
    """poses.group: each row's map number. Each row of a dataset of several maps must name one of them."""
    if run.multi and poses.map is None:
        raise InputError(
            f"{poses.source}: the dataset holds {len(run.groups)} maps ({', '.join(sorted(run.names))}); "
            "the poses need a `map` column naming each row's map"
        )
    poses.group = map_numbers(poses.map if run.multi else None, [g.info for g in run.groups], len(poses))
    poses.refuse(poses.group < 0, lambda i: f"map {poses.map[i]!r} is not one of the dataset's maps "
                 f"({', '.join(sorted(run.names))})")


def _positions(poses: Poses, groups: list[TileGroup]) -> None:
    """Positions in each row's map CRS. A camera off its map is judged by its footprint (--min-in-map),
    not refused here: a photo taken just beyond the edge may look mostly onto the map."""
    if poses.lat is None:
        return
    for k, g in enumerate(groups):
        ok = poses.ok & (poses.group == k)
        x, y = lonlat_to_dataset(poses.lon[ok], poses.lat[ok], g.info.crs_wkt, str(poses.source))
        poses.x[ok], poses.y[ok] = x, y


def in_map_share(corners: np.ndarray, group: np.ndarray, groups: list[TileGroup]) -> np.ndarray:
    """Share of each footprint's area that lies on its own map's mosaic.

    Args:
        corners: (N, 4, 2) footprints, metres of their map's CRS.
        group: (N,) each footprint's map number.
        groups: the maps' TileGroups, in number order.

    Returns:
        (N,) shares in [0, 1]; 1 inside (footprints near an edge reach past it).
    """
    share = np.ones(len(corners))
    for k, g in enumerate(groups):
        box = shapely.box(*g.info.grid.bounds)
        for sel in _blocks(np.flatnonzero(group == k), PAIR_BLOCK):  # a polygon a row: GEOS objects, by block
            polys = corner_polygons(corners[sel])
            part = shapely.area(shapely.intersection(polys, box)) / np.abs(polygon_area(corners[sel]))
            share[sel] = np.where(shapely.covers(box, polys), 1.0, np.clip(part, 0.0, 1.0))
    return share


def _pair_groups(accepted: "Accepted", groups: list[TileGroup], semi: float, zooms) -> PairArrays:
    """pair_footprints per map (footprints only meet their own map's tiles), PAIR_BLOCK footprints at a time (their
    candidates are the memory: a million at once held 1.4 GB of them), in table rows."""
    out_q, out_t, out_iou, candidates = [], [], [], 0
    for k, g in enumerate(groups):
        for local in _blocks(np.flatnonzero(accepted.group == k), PAIR_BLOCK):
            found = pair_footprints(accepted.ring[local], accepted.areas[local], g.index, semi, zooms)
            out_q.append(local[found.query])
            out_t.append(g.rows[found.tile])
            out_iou.append(found.iou)
            candidates += found.candidates
    if not out_q:
        empty = np.zeros(0, np.int64)
        return PairArrays(empty, empty, np.zeros(0), candidates)
    query, tile, iou = np.concatenate(out_q), np.concatenate(out_t), np.concatenate(out_iou)
    order = np.lexsort((tile, -iou, query))
    return PairArrays(query[order], tile[order], iou[order], candidates)


def _blocks(rows: np.ndarray, block: int) -> list[np.ndarray]:
    """``rows`` in consecutive pieces of at most ``block``."""
    return [rows[s:s + block] for s in range(0, len(rows), block)]


@dataclass
class Accepted:
    """The accepted poses: their rows in the pose file and their footprints on the ground."""

    rows: np.ndarray  # indices into the pose file's rows
    corners: np.ndarray  # (n, 4, 2) footprint corners, map CRS
    areas: np.ndarray
    in_map: np.ndarray  # share of each footprint on its map
    group: np.ndarray  # each query's map, by its number
    ring: np.ndarray  # (n, K, 2) the footprint polygons: the corners on flat ground, the outline on terrain
    heights: tuple | None = None  # (camera z, ground z under it) on terrain

    @property
    def location(self) -> np.ndarray:
        """Footprint centres: the mean of the corners (queries.loc_x, loc_y)."""
        return self.corners.mean(axis=1)


@dataclass
class Split:
    """How queries divide into train and test: the rule (a test region or test maps) and, once the
    queries are paired, each query's side and the train pairs dropped for reaching into the test area."""

    kind: str
    region: object | None = None  # shapely geometry of the test area (cross-area, single map)
    description: str | None = None
    test_maps: list[str] | None = None
    test: np.ndarray | None = None  # per accepted query
    dropped: int = 0

    def record(self, seed: int) -> dict:
        """The split as dataset.json records it."""
        return {"kind": self.kind, "test_region": self.description,
                "test_region_wkt": None if self.region is None else self.region.wkt, "test_maps": self.test_maps,
                "seed": seed}


class _Stages:
    """Seconds per stage, for the summary."""

    def __init__(self):
        self.t0 = self.t = time.perf_counter()
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name], self.t = now - self.t, now


@locked("dataset")
def build_pairs(dataset: Path, poses_path: Path, options: PairOptions, overwrite: bool = False) -> PairSummary:
    """Pair the poses in ``poses_path`` with the tiles of ``dataset`` (docs/formats.md for the tables).

    Args:
        dataset: the tiled dataset (a path or a Dataset); its writer lock is held throughout.
        poses_path: the pose file (docs/poses.md).
        options: thresholds, split rule, camera defaults (PairOptions).
        overwrite: replace a pairing made with other arguments.

    Returns:
        The run's PairSummary.

    Raises:
        UsageError, InputError, DatasetError: one line naming the option, file or row.
    """
    options.validate()
    ds = Dataset.of(dataset)
    ds.reload()  # under the writer lock now: what is on disk, not what a caller's Dataset read before
    stages = _Stages()
    flags = ds.read_flags() if options.drop_flagged else None
    groups, manifest, tile_table = load_tile_groups(ds, exclude=flags["tile"] if flags else None)
    run = _Run(ds, options, groups, tile_table, _TileColumns(tile_table), Path(poses_path), _terrains(options, groups))
    record = options.record(poses_path)
    _check_arguments(run, record, overwrite)
    stages("load tiles")

    poses = _read_poses(run, flags)
    stages("read poses")
    fp, in_map = _footprints(poses, run)
    stages("footprints")

    split = _split_rule(run)
    _refuse_straddlers(poses, fp, split)
    accepted = _accept(poses, fp, in_map, run)
    pairs = _pair_groups(accepted, groups, options.semi, options.zooms)
    stages("pairing")
    _assign_sides(split, accepted, pairs, run)
    if not len(pairs.query):
        raise DatasetError(
            f"{ds.path}: no footprint overlaps any tile with IoU > {options.semi}; check the poses' "
            "positions, the camera, and --zooms (footprints far larger or smaller than every tile level never pair)"
        )
    stages("split")

    inputs = {"poses": poses_path, **({"dem": options.dem} if options.dem else {})}
    begin_section(ds.path, "pairing", {"arguments": record}, inputs=inputs)
    counts = _write_tables(run, poses, accepted, split, pairs)
    commit_section(ds.path, "pairing", {
        "thresholds": Thresholds(options.pos, options.semi).describe(),
        "split": split.record(options.seed),
        "counts": counts,
        "dropped_cross_boundary_pairs": split.dropped,
    })
    ds.reload()  # a Dataset the caller passed in sees the new section
    stages("write")
    return _summary(run, poses, accepted, pairs, split, counts, stages)


def _summary(run: _Run, poses: Poses, accepted: Accepted, pairs: PairArrays, split: Split, counts: dict,
             stages: _Stages) -> PairSummary:
    codes = Thresholds(run.options.pos, run.options.semi).codes(pairs.iou)  # every pair passed semi
    zoom = run.tiles.zoom[pairs.tile]
    kinds, sizes = np.unique(np.stack([codes.astype(np.int64), zoom]), axis=1, return_counts=True)
    by_label_zoom = Counter({(LABELS[c], int(z)): int(k) for (c, z), k in zip(kinds.T.tolist(), sizes.tolist())})
    return PairSummary(
        queries_in=len(poses),
        accepted=len(accepted.rows),
        refused=Counter(_reason_kind(r) for r in poses.reason[~poses.ok]),
        refused_examples=_refusal_examples(poses),
        pairs_by_label_zoom=by_label_zoom,
        without_positive=counts["without_positive"],
        per_split=counts["queries_per_split"],
        dropped_cross_boundary=split.dropped,
        seconds=time.perf_counter() - stages.t0,
        stage_seconds=stages.seconds,
    )


def _check_arguments(run: _Run, record: dict, overwrite: bool) -> None:
    """Refuse options the dataset cannot honour, and a rerun with other arguments without --overwrite."""
    ds, options = run.ds, run.options
    if not run.multi and options.test_maps is not None:
        raise UsageError("--test-maps needs a multi-map dataset (one tiled per flight, e.g. by `gtauav import visloc`)")
    if run.multi and options.test_region is not None:
        raise UsageError(f"{ds.path} holds {len(run.groups)} maps: split it by map with --test-maps, not --test-region")
    old = ds.manifest.get("pairing")
    if old and old.get("status") in ("in-progress", "stale"):
        log.info(f"{ds.path}: the previous pairing was {'interrupted' if old['status'] == 'in-progress' else 'stale'}; "
                 "pairing anew")
    if old and not overwrite and old.get("arguments") != record:
        names = ", ".join(TABLES[t].file for t in ("queries", "pairs", "rejects"))
        raise DatasetError(f"{ds.path}: already paired with other arguments; pass --overwrite to replace {names}")
    if options.zooms is not None:
        have = sorted(set(run.tiles.zoom.tolist()))
        missing = [z for z in options.zooms if z not in have]
        if missing:
            raise UsageError(f"--zooms {options.zooms}: level(s) {missing} were not tiled (tiled: {have})")


def _read_poses(run: _Run, flags) -> Poses:
    """The pose file with positions in each row's map CRS; rows off their map, flagged, or whose rendered view
    was drawn from another pose are refused."""
    poses = load_poses(run.poses_path, run.options.camera)
    poses.digest = poses.digests()  # of the rows as read, as render records them
    _refuse_other_renders(run.ds, poses)
    _assign_maps(poses, run)
    _positions(poses, run.groups)
    if run.terrains is None:
        poses.refuse_datums_without_dem(run.options.alt_ref)
    if flags:
        stems = np.array([Path(n).stem in flags["query"] for n in poses.image])
        poses.refuse(stems, "flagged by `gtauav validate` (low texture); --drop-flagged leaves it out")
    return poses


def _refuse_other_renders(ds, poses: Poses) -> None:
    """Rows whose view `gtauav render` drew from another pose or left pending (drone/renders.parquet)."""
    records = read_records(ds.path)
    if not records:
        return
    why = np.full(len(poses), None, dtype=object)
    for i in np.flatnonzero(poses.ok):
        name = str(poses.image[i])
        why[i] = view_mismatch(records.get(name), ds.image(name), poses.digest[i])
    pending, other = why == "pending", why == "other pose"
    poses.refuse(pending, lambda i: f"drone/images/{poses.image[i]}: an interrupted `gtauav render` left this view "
                 "unfinished; rerun `gtauav render` with these poses")
    poses.refuse(other, lambda i: f"drone/images/{poses.image[i]} was rendered from another pose than this row's; "
                 "rerun `gtauav render` with these poses")


def _footprints(poses: Poses, run: _Run):
    """Every pose's ground footprint and the share of it on its map; refuses the poses without one."""
    fx, fy, cx, cy = resolve_intrinsics(poses.fx, poses.fy, poses.cx, poses.cy, poses.hfov, poses.vfov,
                                        poses.width, poses.height)
    ok = poses.ok
    if run.terrains is not None:
        fp = _terrain_footprints(poses, run, fx, fy, cx, cy)
    else:
        safe = lambda a, fill: np.where(ok, a, fill)  # noqa: E731 (keep refused rows finite)
        fp = footprints(
            safe(poses.x, 0.0), safe(poses.y, 0.0), safe(poses.alt, 1.0), safe(poses.roll, 0.0),
            safe(poses.pitch, -90.0), safe(poses.yaw, 0.0), Intrinsics(safe(fx, 1.0), safe(fy, 1.0), safe(cx, 0.5),
            safe(cy, 0.5), safe(poses.width, 1.0), safe(poses.height, 1.0)), run.options.max_range,
        )
    poses.refuse(ok & ~fp.ok, lambda i: fp.reason[i])
    ok = np.flatnonzero(poses.ok)
    in_map = np.ones(len(poses))
    in_map[ok] = in_map_share(fp.ring[ok], poses.group[ok], run.groups)

    def off_map(i):
        info = run.groups[poses.group[i]].info
        minx, miny, maxx, maxy = info.grid.bounds
        where = f" of map {info.name}" if info.name else ""
        camera = ("" if minx <= poses.x[i] <= maxx and miny <= poses.y[i] <= maxy else
                  f"camera position ({poses.x[i]:.1f}, {poses.y[i]:.1f}) lies outside the mosaic{where} "
                  f"[{minx:.1f}, {miny:.1f}, {maxx:.1f}, {maxy:.1f}] and ")
        return (f"{camera}only {100 * in_map[i]:.0f}% of the footprint lies on the mosaic "
                f"(--min-in-map {run.options.min_in_map:g})")

    poses.refuse(in_map < run.options.min_in_map, off_map)
    return fp, in_map


def _terrains(options: PairOptions, groups: list[TileGroup]) -> list | None:
    """Each map's terrain from --dem: the DEM over the map, and around it as far as --max-range (or the DEM)."""
    if options.dem is None:
        return None
    return [open_dem(options.dem, g.info.crs_wkt, g.info.grid.bounds, margin=min(options.max_range, 5000.0))
            for g in groups]


def _terrain_footprints(poses: Poses, run: _Run, fx, fy, cx, cy) -> TerrainFootprints:
    """Footprints on each map's terrain for the rows still usable: the camera's height from its alt_ref, then
    the boundary rays cast (geo/terrain.py); rows whose height or rays fail get the reason."""
    n, k = len(poses), 4 * EDGE_SAMPLES
    out = TerrainFootprints(np.full((n, 4, 2), np.nan), np.zeros(n, bool), np.full(n, None, dtype=object),
                            outline=np.full((n, k, 2), np.nan), cam_z=np.full(n, np.nan), ground_z=np.full(n, np.nan))
    for g, (info, terrain) in enumerate(zip([t.info for t in run.groups], run.terrains)):
        rows = np.flatnonzero(poses.ok & (poses.group == g))
        if not len(rows):
            continue
        z, why = poses.camera_heights(rows, terrain, info.crs_wkt, run.options.alt_ref)
        out.cam_z[rows], out.ground_z[rows] = z, terrain.height(poses.x[rows], poses.y[rows])
        out.reason[rows] = why
        go = rows[why == None]  # noqa: E711
        fp = terrain_footprints(poses.x[go], poses.y[go], z[why == None], poses.roll[go], poses.pitch[go],  # noqa: E711
                                poses.yaw[go], Intrinsics(fx[go], fy[go], cx[go], cy[go], poses.width[go],
                                                          poses.height[go]), terrain, run.options.max_range)
        out.corners[go], out.outline[go], out.ok[go], out.reason[go] = fp.corners, fp.outline, fp.ok, fp.reason
    return out


def _split_rule(run: _Run) -> Split:
    """The split's rule: same-area, or cross-area by test maps (the rule of a dataset of several maps) or by a
    test region."""
    options = run.options
    split = Split(options.split)
    if options.split != "cross-area":
        return split
    if run.multi:
        names = run.names
        test_maps = options.test_maps or splits.default_test_maps(names, options.test_fraction, options.seed)
        unknown = sorted(set(test_maps) - set(names))
        if unknown:
            raise UsageError(f"--test-maps {unknown}: not maps of {run.ds.path} (maps: {', '.join(names)})")
        if set(test_maps) == set(names):
            raise UsageError(f"--test-maps names every map ({', '.join(names)}); leave at least one for training")
        split.test_maps, split.description = test_maps, f"maps {', '.join(test_maps)}"
        return split  # no footprint straddles: each pairs with its own map's tiles only
    info = run.groups[0].info
    if options.test_region is not None:
        split.region = splits.read_test_region(options.test_region, info.crs_wkt)
        split.description = f"polygons from {options.test_region}"
    else:
        split.region, split.description = splits.default_test_region(info.grid.bounds)
    shapely.prepare(split.region)
    return split


def _refuse_straddlers(poses: Poses, fp, split: Split) -> None:
    """A footprint on both sides of the test region's boundary would overlap both splits."""
    if split.region is None:
        return
    ok = np.flatnonzero(poses.ok)
    side = splits.footprint_sides(split.region, fp.ring[ok])
    straddle = np.zeros(len(poses), bool)
    straddle[ok[side == 0]] = True
    poses.refuse(straddle, "footprint straddles the cross-area boundary (it would overlap both splits)")


def _accept(poses: Poses, fp, in_map, run: _Run) -> Accepted:
    """The poses not refused (with --strict, any refusal is an error)."""
    keep = np.flatnonzero(poses.ok)
    if run.options.strict and len(keep) < len(poses):
        first = np.flatnonzero(~poses.ok)[:5]
        detail = "; ".join(f"row {i + 1} ({poses.image[i] or '?'}): {poses.reason[i]}" for i in first)
        raise InputError(f"{run.poses_path}: --strict and {len(poses) - len(keep)} row(s) refused: {detail}")
    if not len(poses):
        raise InputError(f"{run.poses_path}: has a header but no pose rows")
    if not len(keep):
        raise InputError(f"{run.poses_path}: every row was refused; first reason: {poses.reason[0]}")
    ring = fp.ring[keep]
    return Accepted(keep, fp.corners[keep], np.abs(polygon_area(ring)), in_map[keep], poses.group[keep], ring,
                    None if fp.ring is fp.corners else (fp.cam_z[keep], fp.ground_z[keep]))


def _assign_sides(split: Split, accepted: Accepted, pairs: PairArrays, run: _Run) -> None:
    """Each query's side; cross-area by region drops the train pairs whose tile is centred in the test area."""
    if split.test_maps is not None:
        split.test = np.isin(np.asarray(run.names, dtype=object)[accepted.group], split.test_maps)
    elif split.region is None:
        split.test = splits.same_area(len(accepted.rows), run.options.test_fraction, run.options.seed)
    else:
        split.test = splits.footprint_sides(split.region, accepted.ring) > 0
        tile_test = splits.in_region(split.region, run.tiles.centers)
        leak = ~split.test[pairs.query] & tile_test[pairs.tile]
        split.dropped = int(leak.sum())
        pairs.query, pairs.tile, pairs.iou = pairs.query[~leak], pairs.tile[~leak], pairs.iou[~leak]


def _refusal_examples(poses: Poses, per_kind: int = 3) -> dict[str, list[str]]:
    """A few refused rows of each reason kind, named by row and image with their values."""
    out: dict[str, list[str]] = {}
    for i in np.flatnonzero(~poses.ok):
        kind = out.setdefault(_reason_kind(poses.reason[i]), [])
        if len(kind) < per_kind:
            kind.append(f"row {i + 1} ({poses.image[i] or 'no image name'}): {poses.reason[i]}")
    return out


def _reason_kind(reason: str) -> str:
    """Group reasons for the summary: drop the row-specific numbers."""
    return re.sub(r"-?\d+(\.\d+)?", "#", reason)


class _TileColumns:
    """zoom, offset and centre of every row of the tile table (all maps)."""

    def __init__(self, table):
        self.zoom = table.column("zoom").to_numpy().astype(np.int64)
        self.offset = table.column("offset").to_numpy().astype(np.int64)
        b = {c: table.column(c).to_numpy() for c in ("minx", "miny", "maxx", "maxy")}
        self.centers = np.stack([(b["minx"] + b["maxx"]) / 2, (b["miny"] + b["maxy"]) / 2], -1)


def _footprint_geometry(corners: np.ndarray, group: np.ndarray, run: _Run):
    """Footprint polygons in the dataset's geometry CRS, as WKB (made PAIR_BLOCK at a time): a map's own CRS, or
    lon/lat for a dataset of several maps, whose maps' metres are converted to it (docs/formats.md)."""
    crs_wkt = run.ds.geometry_crs
    out = corners.copy()
    for k, g in enumerate(run.groups):
        sel = group == k
        if sel.any() and g.info.crs_wkt != crs_wkt:
            out[sel, :, 0], out[sel, :, 1] = dataset_to_lonlat(corners[sel, :, 0], corners[sel, :, 1], g.info.crs_wkt)
    blocks = (corner_polygons(out[rows]) for rows in _blocks(np.arange(len(out)), PAIR_BLOCK))
    return encode_geometry(blocks), crs_wkt


def _write_tables(run: _Run, poses: Poses, accepted: Accepted, split: Split, pairs: PairArrays) -> dict:
    """queries, pairs and rejects (each atomically); returns the counts for the manifest."""
    keep, location = accepted.rows, accepted.location
    n = len(keep)
    query_id = np.array([Path(poses.image[i]).stem for i in keep], dtype=object)
    side = np.where(split.test, "test", "train")
    codes = Thresholds(run.options.pos, run.options.semi).codes(pairs.iou)
    n_pos = np.bincount(pairs.query[codes == LABELS.index(POSITIVE)], minlength=n)
    n_semi = np.bincount(pairs.query[codes == LABELS.index(SEMIPOSITIVE)], minlength=n)
    poly, crs_wkt = _footprint_geometry(accepted.ring, accepted.group, run)
    write_dataset_table(run.ds.path, "queries", _query_columns(run, poses, accepted, query_id, side, n_pos, n_semi),
                        geometry=poly, crs_wkt=crs_wkt)
    del poly

    tiles = run.tiles
    centers = tiles.centers[pairs.tile]
    write_dataset_table(run.ds.path, "pairs", {
        "query_id": _take_strings(query_id, pairs.query),
        "tile_id": run.tile_table.column("tile_id").combine_chunks().take(pa.array(pairs.tile)),
        "zoom": tiles.zoom[pairs.tile],
        "offset": tiles.offset[pairs.tile],
        "iou": pairs.iou,
        "label": _take_strings(LABELS, codes),
        "distance": np.hypot(location[pairs.query, 0] - centers[:, 0], location[pairs.query, 1] - centers[:, 1]),
        "split": _take_strings(("train", "test"), split.test.astype(np.int8)[pairs.query]),
    })
    refused = np.flatnonzero(~poses.ok)
    write_dataset_table(run.ds.path, "rejects", {
        "row": refused + 1, "image": poses.image[refused], "reason": poses.reason[refused],
        "source": np.full(len(refused), str(poses.source)),
    })
    has_pos = n_pos > 0
    return {
        "queries_in": len(poses),
        "queries": n,
        "refused": int(len(refused)),
        "pairs": int(len(pairs.query)),
        "positive_pairs": int((codes == LABELS.index(POSITIVE)).sum()),
        "semipositive_pairs": int((codes == LABELS.index(SEMIPOSITIVE)).sum()),
        "queries_per_split": {s: int((side == s).sum()) for s in ("train", "test")},
        "without_positive": {s: int(((side == s) & ~has_pos).sum()) for s in ("train", "test")},
    }


def _take_strings(values, index: np.ndarray) -> pa.Array:
    """values[index] as an Arrow string array: the strings copied into one buffer, no Python object a row."""
    return pa.array([str(v) for v in values], pa.string()).take(pa.array(index))


def _query_columns(run: _Run, poses: Poses, accepted: Accepted, query_id, side, n_pos, n_semi) -> dict:
    """queries.parquet's columns (tables/format.py QUERIES) for the accepted poses."""
    keep = accepted.rows
    fx, fy, cx, cy = resolve_intrinsics(poses.fx[keep], poses.fy[keep], poses.cx[keep], poses.cy[keep],
                                        poses.hfov[keep], poses.vfov[keep], poses.width[keep], poses.height[keep])
    cols = {"query_id": query_id, "image": poses.image[keep], "row": keep + 1, "pose_digest": poses.digest[keep]}
    if run.multi:
        cols["map"] = np.asarray(run.names, dtype=object)[accepted.group]
    for name in ("x", "y"):
        cols[f"cam_{name}"] = getattr(poses, name)[keep]
    for name in ("alt", "roll", "pitch", "yaw", "hfov", "vfov"):
        cols[name] = getattr(poses, name)[keep]
    cols.update(fx=fx, fy=fy, cx=cx, cy=cy, width=poses.width[keep].astype(np.int64),
                height=poses.height[keep].astype(np.int64), loc_x=accepted.location[:, 0],
                loc_y=accepted.location[:, 1], footprint_area=accepted.areas, in_map_share=accepted.in_map,
                split=side, n_positive=n_pos, n_semipositive=n_semi)
    if poses.lat is not None:
        cols["lat"], cols["lon"] = poses.lat[keep], poses.lon[keep]
    if accepted.heights is not None:
        cols["alt_ref"] = poses.alt_refs(run.options.alt_ref)[keep]
        cols["cam_z"], cols["ground_z"] = accepted.heights
    for k, name in enumerate(CORNER_NAMES):
        cols[f"corner_{name}_x"] = accepted.corners[:, k, 0]
        cols[f"corner_{name}_y"] = accepted.corners[:, k, 1]
    return cols
