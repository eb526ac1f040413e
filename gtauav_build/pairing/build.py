"""`gtauav pair`: poses -> footprints -> pairs -> split -> tables.

Outputs (docs/formats.md): queries.parquet, pairs.parquet, rejects.parquet
and the "pairing" section of dataset.json. The section is marked
"in-progress" before the tables are replaced and "complete" after, so a
reader can tell a finished set from an interrupted one; each table is itself
written atomically.
"""

from __future__ import annotations

import itertools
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
from ..geo.crs import lonlat_to_dataset
from ..geo.footprint import EDGE_SAMPLES, TerrainFootprints, corner_polygons, footprints, terrain_footprints
from ..geo.terrain import ALT_REFS, open_dem
from ..log import get_logger
from ..memory import give_back_freed
from ..tables.format import TABLES
from ..tables.geoparquet import EncodedGeometry, merge_geometry, read_table
from ..tables.labels import Thresholds
from ..tables.lock import locked
from ..tables.manifest import begin_section, commit_section
from ..tables.renders import read_records, view_mismatch
from ..tiles.maps import MapInfo
from . import splits
from .iou import polygon_area
from .outputs import Accepted, PairTables, Target, TileColumns, footprint_geometry
from .pairs import PairArrays, TileIndex, pair_footprints
from .poses import CameraDefaults, Poses, check_required, find_duplicates, image_names, poses_from_table, query_ids, read_pose_blocks

log = get_logger("pair")
PAIR_BLOCK = 1 << 17  # footprints paired (and polygons made) at a time: bounded memory, the same pairs
ONE_PASS = 1 << 20  # a pose file of up to this many rows is read, judged and paired at once
POSE_BLOCK = 1 << 18  # the rows of a longer file read at a time, twice (judged, then paired): its memory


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
    tiles: TileColumns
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
        minx, miny, maxx, maxy = g.info.grid.bounds
        box = shapely.box(minx, miny, maxx, maxy)
        x, y = corners[..., 0], corners[..., 1]
        # the box covers a polygon exactly when it holds every vertex (a box is convex): GEOS only for the rest
        inside = ((x >= minx) & (x <= maxx) & (y >= miny) & (y <= maxy)).all(axis=1)
        for sel in _blocks(np.flatnonzero((group == k) & ~inside), PAIR_BLOCK):  # GEOS objects, by block
            polys = corner_polygons(corners[sel])
            part = shapely.area(shapely.intersection(polys, box)) / np.abs(polygon_area(corners[sel]))
            share[sel] = np.where(shapely.covers(box, polys), 1.0, np.clip(part, 0.0, 1.0))
    return share


def _pair_groups(accepted: Accepted, groups: list[TileGroup], semi: float, zooms) -> PairArrays:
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
class Split:
    """How queries divide into train and test: the rule (a test region or test maps) and, once the
    queries are paired, the train pairs dropped for reaching into the test area."""

    kind: str
    region: object | None = None  # shapely geometry of the test area (cross-area, single map)
    description: str | None = None
    test_maps: list[str] | None = None
    tile_test: np.ndarray | None = None  # per tile: centred in the test region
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

    A pose file of more than ONE_PASS rows is read POSE_BLOCK rows at a time, twice: once to judge every row (the
    same-area split draws from the number accepted, GeoParquet's metadata needs every footprint's bounds), then
    to pair and write the tables block by block; memory is bounded by a block, the tables are the same bytes.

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
    run = _Run(ds, options, groups, tile_table, TileColumns(tile_table), Path(poses_path), _terrains(options, groups))
    record = options.record(poses_path)
    _check_arguments(run, record, overwrite)
    stages("load tiles")

    blocks = _PoseBlocks(run, flags, _split_rule(run))
    stages("read poses")
    judged = blocks.judge_all()
    stages("judge poses")
    with PairTables(_target(run), judged.geometry) as out:
        _pair_blocks(blocks, judged, out)
        out.close()
        stages("pair and write")
        if not out.counts["pairs"]:
            raise DatasetError(
                f"{ds.path}: no footprint overlaps any tile with IoU > {options.semi}; check the poses' "
                "positions, the camera, and --zooms (footprints far larger or smaller than every tile level never "
                "pair)")
        inputs = {"poses": poses_path, **({"dem": options.dem} if options.dem else {})}
        begin_section(ds.path, "pairing", {"arguments": record}, inputs=inputs)
    # the three tables are renamed into place as the block ends; the section says "complete" after
    commit_section(ds.path, "pairing", {
        "thresholds": Thresholds(options.pos, options.semi).describe(),
        "split": blocks.split.record(options.seed),
        "counts": out.manifest_counts(),
        "dropped_cross_boundary_pairs": blocks.split.dropped,
    })
    ds.reload()  # a Dataset the caller passed in sees the new section
    stages("commit")
    return _summary(out, blocks.split, stages)


def _summary(out: PairTables, split: Split, stages: _Stages) -> PairSummary:
    counts = out.manifest_counts()
    return PairSummary(
        queries_in=counts["queries_in"],
        accepted=counts["queries"],
        refused=out.refused,
        refused_examples=out.refused_examples,
        pairs_by_label_zoom=out.by_label_zoom,
        without_positive=counts["without_positive"],
        per_split=counts["queries_per_split"],
        dropped_cross_boundary=split.dropped,
        seconds=time.perf_counter() - stages.t0,
        stage_seconds=stages.seconds,
    )


def _target(run: _Run) -> Target:
    """What PairTables needs of the run."""
    return Target(run.ds.path, run.ds.geometry_crs, [g.info.crs_wkt for g in run.groups],
                  run.names if run.multi else None, run.tiles, Thresholds(run.options.pos, run.options.semi),
                  run.options.alt_ref)


def _pair_blocks(blocks: "_PoseBlocks", judged: "_Judged", out: PairTables) -> None:
    """Pair each block's accepted poses and write them (pass two)."""
    run, split = blocks.run, blocks.split
    test = (splits.same_area(judged.accepted, run.options.test_fraction, run.options.seed)
            if split.kind == "same-area" else None)
    start = 0
    for k, (poses, fp, in_map) in enumerate(blocks):
        accepted = _accept(poses, fp, in_map)
        del fp, in_map  # what pairing needs of them is in accepted
        if len(accepted.rows) != judged.per_block[k]:
            raise InputError(f"{run.poses_path}: the file changed while it was paired (rows {poses.first_row + 1}-"
                             f"{poses.first_row + len(poses)}); pair it again")
        pairs = _pair_groups(accepted, run.groups, run.options.semi, run.options.zooms)
        side = _assign_sides(split, accepted, pairs, run, None if test is None else test[start:start + len(accepted.rows)])
        written = out.add_pairs(poses, accepted, side, pairs)
        del pairs
        give_back_freed()  # the pairs and their columns, before the queries' columns are made
        out.add_queries(poses, accepted, side, written)
        start += len(accepted.rows)
        del accepted, poses
        give_back_freed()  # the block: the next one starts from the tables' buffers


@dataclass
class _Judged:
    """What the first pass learns of the whole file: accepted rows per block, and the accepted footprints'
    geometry types and bounds."""

    per_block: list[int]
    geometry: EncodedGeometry

    @property
    def accepted(self) -> int:
        """Accepted rows in all."""
        return sum(self.per_block)


class _PoseBlocks:
    """The pose file a block of POSE_BLOCK rows at a time, each block read, checked against the whole file's
    query ids, given its footprints and judged. A file of up to ONE_PASS rows is one block, judged once and kept
    for pairing; a longer one is judged again when paired (memory bounded by a block, twice the judging)."""

    def __init__(self, run: _Run, flags, split: Split):
        self.run, self.flags, self.split = run, flags, split
        reader = read_pose_blocks(run.poses_path, POSE_BLOCK)
        head, rows = [], 0
        for block in reader:
            head.append(block)
            rows += block.num_rows
            if rows > ONE_PASS:
                break
        self.duplicates = None  # one block: its own
        self._table = None if rows > ONE_PASS else pa.concat_tables(head)  # the one block, until judged
        self._judged = None  # the one block judged, until paired
        if rows > ONE_PASS:  # the file's repeated query ids first
            check_required(head[0], run.poses_path)
            self.duplicates = find_duplicates(
                (image_names(b) for b in itertools.chain(head, reader)),
                lambda: (image_names(b) for b in read_pose_blocks(run.poses_path, POSE_BLOCK)))

    def __iter__(self):
        """(poses, footprints, in-map shares) of each block, in row order. The one block of a short file is judged
        once, kept, and handed over when paired (this object keeps no reference to it then)."""
        if self._judged is not None:
            yield self._hand_over()
            return
        one = self._table is not None
        tables = [self._table] if one else read_pose_blocks(self.run.poses_path, POSE_BLOCK)
        self._table, start = None, 0
        for table in tables:
            judged = self._judge(table, start)
            self._judged = judged if one else None
            yield judged
            start += table.num_rows

    def _hand_over(self) -> tuple:
        judged, self._judged = self._judged, None
        return judged

    def _judge(self, table: pa.Table, first_row: int) -> tuple:
        poses = _read_poses(self.run, self.flags, table, first_row, self.duplicates)
        fp, in_map = _footprints(poses, self.run)
        _refuse_straddlers(poses, fp, self.split)
        return poses, fp, in_map

    def judge_all(self) -> _Judged:
        """Pass one: every block judged; --strict, a file without rows and a file without an accepted row are
        refused here, before anything is written."""
        per_block, rows, refused, first = [], 0, [], None
        geometry = EncodedGeometry(None, [], None)  # the accepted footprints' types and bounds so far
        for poses, fp, in_map in self:
            accepted = _accept(poses, fp, in_map)
            per_block.append(len(accepted.rows))
            geometry = merge_geometry([geometry, footprint_geometry(accepted.ring, accepted.group, _target(self.run))])
            rows += len(poses)
            first = poses.reason[0] if first is None and len(poses) else first
            refused += [(poses.first_row + i, poses.image[i], poses.reason[i])
                        for i in np.flatnonzero(~poses.ok)[:5 - len(refused)]]
        self._refuse_empty(rows, sum(per_block), refused, first)
        give_back_freed()  # the judging's polygons: pairing starts from the kept block alone
        return _Judged(per_block, geometry)

    def _refuse_empty(self, rows: int, accepted: int, refused: list, first_reason) -> None:
        """--strict with a refused row, a file of no rows, a file of no accepted row: errors naming rows."""
        path = self.run.poses_path
        if self.run.options.strict and accepted < rows:
            detail = "; ".join(f"row {i + 1} ({image or '?'}): {reason}" for i, image, reason in refused)
            raise InputError(f"{path}: --strict and {rows - accepted} row(s) refused: {detail}")
        if not rows:
            raise InputError(f"{path}: has a header but no pose rows")
        if not accepted:
            raise InputError(f"{path}: every row was refused; first reason: {first_reason}")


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


def _read_poses(run: _Run, flags, table: pa.Table, first_row: int, duplicates) -> Poses:
    """A block of the pose file with positions in each row's map CRS; rows off their map, flagged, or whose
    rendered view was drawn from another pose are refused."""
    poses = poses_from_table(table, run.poses_path, run.options.camera, first_row, duplicates)
    poses.digest = poses.digests()  # of the rows as read, as render records them
    _refuse_other_renders(run.ds, poses)
    _assign_maps(poses, run)
    _positions(poses, run.groups)
    if run.terrains is None:
        poses.refuse_datums_without_dem(run.options.alt_ref)
    if flags:
        stems = np.array([q in flags["query"] for q in query_ids(poses.image)], dtype=bool)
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


def _accept(poses: Poses, fp, in_map) -> Accepted:
    """The block's poses not refused, with their footprints."""
    keep = np.flatnonzero(poses.ok)
    corners = fp.corners[keep]
    ring = corners if fp.ring is fp.corners else fp.ring[keep]  # flat ground: the corners are the polygon
    return Accepted(keep, corners, np.abs(polygon_area(ring)), in_map[keep], poses.group[keep], ring,
                    None if fp.ring is fp.corners else (fp.cam_z[keep], fp.ground_z[keep]))


def _assign_sides(split: Split, accepted: Accepted, pairs: PairArrays, run: _Run, same_area) -> np.ndarray:
    """A block's test queries (``same_area``: the same-area draw's share of them); cross-area by region drops the
    train pairs whose tile is centred in the test area.

    Args:
        split: the rule; its ``dropped`` counts the pairs dropped.
        accepted: the block's accepted poses.
        pairs: their pairs (filtered here).
        run: the dataset's maps and tiles.
        same_area: the block's slice of the same-area split, or None for a cross-area one.

    Returns:
        (len(accepted.rows),) bool: test queries.
    """
    if split.test_maps is not None:
        return np.isin(np.asarray(run.names, dtype=object)[accepted.group], split.test_maps)
    if split.region is None:
        return same_area
    test = splits.footprint_sides(split.region, accepted.ring) > 0
    if split.tile_test is None:
        split.tile_test = splits.in_region(split.region, run.tiles.centers)
    leak = ~test[pairs.query] & split.tile_test[pairs.tile]
    split.dropped += int(leak.sum())
    pairs.query, pairs.tile, pairs.iou = pairs.query[~leak], pairs.tile[~leak], pairs.iou[~leak]
    return test
