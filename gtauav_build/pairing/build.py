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
from ..geo.camera import resolve_intrinsics
from ..geo.crs import dataset_to_lonlat, lonlat_to_dataset
from ..geo.footprint import CORNER_NAMES, corner_polygons, footprints
from ..log import get_logger
from ..tables.geoparquet import read_table, write_table
from ..tables.labels import Thresholds
from ..tables.lock import locked
from ..tables.manifest import file_fingerprint, update_section
from ..tables.renders import read_records, view_mismatch
from ..tiles.maps import MapInfo, lonlat_wkt
from . import splits
from .iou import polygon_area
from .pairs import PairArrays, TileIndex, pair_footprints
from .poses import CameraDefaults, Poses, load_poses

log = get_logger("pair")

QUERIES, PAIRS, REJECTS = "queries.parquet", "pairs.parquet", "rejects.parquet"


@dataclass
class PairOptions:
    """`gtauav pair`'s settings (docs/formats.md); the manifest records them."""
    pos: float = 0.39
    semi: float = 0.14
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
    multi = ds.is_multi_map
    needed = ["tile_id", "zoom", "offset", "x", "y", "minx", "miny", "maxx", "maxy"] + (["map"] if multi else [])
    table = read_table(ds.table_path("tiles"), needed, "tile index")
    if exclude:
        table = table.filter(pc.invert(pc.is_in(table.column("tile_id"), value_set=pa.array(sorted(exclude)))))
    cols = {c: table.column(c).to_numpy() for c in ("zoom", "offset", "x", "y", "minx", "miny", "maxx", "maxy")}
    names = np.asarray(table.column("map").to_pylist(), dtype=object) if multi else None
    groups = []
    for info in ds.maps():
        rows = np.flatnonzero(names == info.name) if multi else np.arange(table.num_rows)
        index = TileIndex(
            info.grid,
            *(cols[c][rows].astype(np.int64) for c in ("zoom", "offset", "x", "y")),
            np.stack([cols[c][rows] for c in ("minx", "miny", "maxx", "maxy")], -1),
        )
        groups.append(TileGroup(info, index, rows))
    return groups, manifest, table


def load_tile_index(dataset: Path, exclude: set | None = None) -> tuple[TileIndex, dict, object]:
    """The TileIndex of a single-map dataset."""
    groups, manifest, table = load_tile_groups(dataset, exclude)
    if len(groups) != 1:
        raise DatasetError(f"{dataset}: holds {len(groups)} maps; use load_tile_groups")
    return groups[0].index, manifest, table


def _check_maps(poses: Poses, groups: list[TileGroup]) -> None:
    names = sorted(g.info.name for g in groups)
    if poses.map is None:
        raise InputError(
            f"{poses.source}: the dataset holds {len(names)} maps ({', '.join(names)}); "
            "the poses need a `map` column naming each row's map"
        )
    poses.refuse(~np.isin(poses.map, names),
                 lambda i: f"map {poses.map[i]!r} is not one of the dataset's maps ({', '.join(names)})")


def _positions(poses: Poses, groups: list[TileGroup], multi: bool) -> None:
    """Positions in each row's map CRS. A camera off its map is judged by its footprint (--min-in-map),
    not refused here: a photo taken just beyond the edge may look mostly onto the map."""
    for g in groups:
        rows = (poses.map == g.info.name) if multi else np.ones(len(poses), bool)
        ok = poses.ok & rows
        if poses.lat is not None:
            x, y = lonlat_to_dataset(poses.lon[ok], poses.lat[ok], g.info.crs_wkt, str(poses.source))
            poses.x[ok], poses.y[ok] = x, y


def in_map_share(corners: np.ndarray, qmap, groups: list[TileGroup]) -> np.ndarray:
    """Share of each footprint's area on its map's mosaic (1 inside; footprints near an edge reach past it)."""
    share = np.ones(len(corners))
    for g in groups:
        sel = np.ones(len(corners), bool) if qmap is None else (qmap == g.info.name)
        if not sel.any():
            continue
        box = shapely.box(*g.info.grid.bounds)
        polys = corner_polygons(corners[sel])
        part = shapely.area(shapely.intersection(polys, box)) / np.abs(polygon_area(corners[sel]))
        share[sel] = np.where(shapely.covers(box, polys), 1.0, np.clip(part, 0.0, 1.0))
    return share


def _pair_groups(corners, areas, qmap, groups, semi, zooms) -> PairArrays:
    """pair_footprints per map (footprints only meet their own map's tiles), in table rows."""
    out_q, out_t, out_iou, candidates = [], [], [], 0
    for g in groups:
        local = np.arange(len(corners)) if qmap is None else np.flatnonzero(qmap == g.info.name)
        if not len(local):
            continue
        found = pair_footprints(corners[local], areas[local], g.index, semi, zooms)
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


@dataclass
class Accepted:
    """The accepted poses: their rows in the pose file and their footprints on the ground."""

    rows: np.ndarray  # indices into the pose file's rows
    corners: np.ndarray  # (n, 4, 2) footprint corners, map CRS
    areas: np.ndarray
    in_map: np.ndarray  # share of each footprint on its map
    qmap: np.ndarray | None  # each query's map (multi-map datasets)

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
    """Pair the poses in ``poses_path`` with the tiles of ``dataset`` (docs/formats.md for the tables)."""
    options.validate()
    ds = Dataset.of(dataset)
    ds.reload()  # under the writer lock now: what is on disk, not what a caller's Dataset read before
    stages = _Stages()
    flags = ds.read_flags() if options.drop_flagged else None
    groups, manifest, tile_table = load_tile_groups(ds, exclude=flags["tile"] if flags else None)
    multi = ds.is_multi_map
    tiles = _TileColumns(tile_table)
    record = options.record(poses_path)
    _check_arguments(ds, manifest, options, groups, multi, tiles, record, overwrite)
    stages("load tiles")

    poses = _read_poses(ds, poses_path, options, groups, multi, flags)
    stages("read poses")
    fp, in_map = _footprints(poses, options, groups, multi)
    stages("footprints")

    split = _split_rule(ds, options, groups, multi)
    _refuse_straddlers(poses, fp, split)
    accepted = _accept(poses, fp, in_map, options, poses_path, multi)
    pairs = _pair_groups(accepted.corners, accepted.areas, accepted.qmap, groups, options.semi, options.zooms)
    stages("pairing")
    _assign_sides(split, accepted, pairs, tiles, options)
    if not len(pairs.query):
        raise DatasetError(
            f"{ds.path}: no footprint overlaps any tile with IoU > {options.semi}; check the poses' "
            "positions, the camera, and --zooms (footprints far larger or smaller than every tile level never pair)"
        )
    stages("split")

    tiles_version = manifest["tiles"].get("version")  # readers refuse these pairs once the tiles change
    provenance = {"arguments": record, "tiles_version": tiles_version, "poses_fingerprint": file_fingerprint(poses_path)}
    update_section(ds.path, "pairing", {**provenance, "status": "in-progress"})
    counts = _write_tables(ds, poses, accepted, split, pairs, tiles, tile_table, options, groups)
    update_section(ds.path, "pairing", {
        **provenance,
        "status": "complete",
        "thresholds": Thresholds(options.pos, options.semi).describe(),
        "split": split.record(options.seed),
        "counts": counts,
        "dropped_cross_boundary_pairs": split.dropped,
    })
    ds.reload()  # a Dataset the caller passed in sees the new section
    stages("write")

    labels = Thresholds(options.pos, options.semi).label(pairs.iou)  # every pair passed semi
    return PairSummary(
        queries_in=len(poses),
        accepted=len(accepted.rows),
        refused=Counter(_reason_kind(r) for r in poses.reason[~poses.ok]),
        refused_examples=_refusal_examples(poses),
        pairs_by_label_zoom=Counter(zip(labels.tolist(), tiles.zoom[pairs.tile].tolist())),
        without_positive=counts["without_positive"],
        per_split=counts["queries_per_split"],
        dropped_cross_boundary=split.dropped,
        seconds=time.perf_counter() - stages.t0,
        stage_seconds=stages.seconds,
    )


def _check_arguments(ds, manifest, options, groups, multi, tiles, record, overwrite) -> None:
    """Refuse options the dataset cannot honour, and a rerun with other arguments without --overwrite."""
    if not multi and options.test_maps is not None:
        raise UsageError("--test-maps needs a multi-map dataset (one tiled per flight, e.g. by `gtauav import visloc`)")
    if multi and options.test_region is not None:
        raise UsageError(f"{ds.path} holds {len(groups)} maps: split it by map with --test-maps, not --test-region")
    old = manifest.get("pairing")
    if old and old.get("status") in ("in-progress", "stale"):
        log.info(f"{ds.path}: the previous pairing was {'interrupted' if old['status'] == 'in-progress' else 'stale'}; "
                 "pairing anew")
    if old and not overwrite and old.get("arguments") != record:
        raise DatasetError(
            f"{ds.path}: already paired with other arguments; pass --overwrite to replace "
            f"{QUERIES}, {PAIRS} and {REJECTS}"
        )
    if options.zooms is not None:
        have = sorted(set(tiles.zoom.tolist()))
        missing = [z for z in options.zooms if z not in have]
        if missing:
            raise UsageError(f"--zooms {options.zooms}: level(s) {missing} were not tiled (tiled: {have})")


def _read_poses(ds, poses_path, options, groups, multi, flags) -> Poses:
    """The pose file with positions in each row's map CRS; rows off their map, flagged, or whose rendered view
    was drawn from another pose are refused."""
    poses = load_poses(poses_path, options.camera)
    poses.digest = poses.digests()  # of the rows as read, as render records them
    _refuse_other_renders(ds, poses)
    if multi:
        _check_maps(poses, groups)
    _positions(poses, groups, multi)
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


def _footprints(poses: Poses, options: PairOptions, groups, multi):
    """Every pose's ground footprint and the share of it on its map; refuses the poses without one."""
    fx, fy, cx, cy = resolve_intrinsics(poses.fx, poses.fy, poses.cx, poses.cy, poses.hfov, poses.vfov,
                                        poses.width, poses.height)
    ok = poses.ok
    safe = lambda a, fill: np.where(ok, a, fill)  # noqa: E731 (keep refused rows finite)
    fp = footprints(
        safe(poses.x, 0.0), safe(poses.y, 0.0), safe(poses.alt, 1.0), safe(poses.roll, 0.0),
        safe(poses.pitch, -90.0), safe(poses.yaw, 0.0), safe(fx, 1.0), safe(fy, 1.0), safe(cx, 0.5), safe(cy, 0.5),
        safe(poses.width, 1.0), safe(poses.height, 1.0), options.max_range,
    )
    poses.refuse(ok & ~fp.ok, lambda i: fp.reason[i])
    ok = np.flatnonzero(poses.ok)
    in_map = np.ones(len(poses))
    in_map[ok] = in_map_share(fp.corners[ok], poses.map[ok] if multi else None, groups)
    bounds = {g.info.name: g.info.grid.bounds for g in groups}

    def off_map(i):
        minx, miny, maxx, maxy = bounds[poses.map[i] if multi else groups[0].info.name]
        where = f" of map {poses.map[i]}" if multi else ""
        camera = ("" if minx <= poses.x[i] <= maxx and miny <= poses.y[i] <= maxy else
                  f"camera position ({poses.x[i]:.1f}, {poses.y[i]:.1f}) lies outside the mosaic{where} "
                  f"[{minx:.1f}, {miny:.1f}, {maxx:.1f}, {maxy:.1f}] and ")
        return f"{camera}only {100 * in_map[i]:.0f}% of the footprint lies on the mosaic (--min-in-map {options.min_in_map:g})"

    poses.refuse(in_map < options.min_in_map, off_map)
    return fp, in_map


def _split_rule(ds, options: PairOptions, groups, multi) -> Split:
    """The split's rule: same-area, cross-area by test maps (multi-map), or by a test region."""
    split = Split(options.split)
    if options.split != "cross-area":
        return split
    if multi:
        names = [g.info.name for g in groups]
        test_maps = options.test_maps or splits.default_test_maps(names, options.test_fraction, options.seed)
        unknown = sorted(set(test_maps) - set(names))
        if unknown:
            raise UsageError(f"--test-maps {unknown}: not maps of {ds.path} (maps: {', '.join(names)})")
        if set(test_maps) == set(names):
            raise UsageError(f"--test-maps names every map ({', '.join(names)}); leave at least one for training")
        split.test_maps, split.description = test_maps, f"maps {', '.join(test_maps)}"
        return split  # no footprint straddles: each pairs with its own map's tiles only
    if options.test_region is not None:
        split.region = splits.read_test_region(options.test_region, groups[0].info.crs_wkt)
        split.description = f"polygons from {options.test_region}"
    else:
        split.region, split.description = splits.default_test_region(groups[0].info.grid.bounds)
    shapely.prepare(split.region)
    return split


def _refuse_straddlers(poses: Poses, fp, split: Split) -> None:
    """A footprint on both sides of the test region's boundary would overlap both splits."""
    if split.region is None:
        return
    ok = np.flatnonzero(poses.ok)
    side = splits.footprint_sides(split.region, fp.corners[ok])
    straddle = np.zeros(len(poses), bool)
    straddle[ok[side == 0]] = True
    poses.refuse(straddle, "footprint straddles the cross-area boundary (it would overlap both splits)")


def _accept(poses: Poses, fp, in_map, options: PairOptions, poses_path, multi) -> Accepted:
    """The poses not refused (with --strict, any refusal is an error)."""
    keep = np.flatnonzero(poses.ok)
    if options.strict and len(keep) < len(poses):
        first = np.flatnonzero(~poses.ok)[:5]
        detail = "; ".join(f"row {i + 1} ({poses.image[i] or '?'}): {poses.reason[i]}" for i in first)
        raise InputError(f"{poses_path}: --strict and {len(poses) - len(keep)} row(s) refused: {detail}")
    if not len(poses):
        raise InputError(f"{poses_path}: has a header but no pose rows")
    if not len(keep):
        raise InputError(f"{poses_path}: every row was refused; first reason: {poses.reason[0]}")
    corners = fp.corners[keep]
    return Accepted(keep, corners, np.abs(polygon_area(corners)), in_map[keep], poses.map[keep] if multi else None)


def _assign_sides(split: Split, accepted: Accepted, pairs: PairArrays, tiles, options: PairOptions) -> None:
    """Each query's side; cross-area by region drops the train pairs whose tile is centred in the test area."""
    if split.test_maps is not None:
        split.test = np.isin(accepted.qmap, split.test_maps)
    elif split.region is None:
        split.test = splits.same_area(len(accepted.rows), options.test_fraction, options.seed)
    else:
        split.test = splits.footprint_sides(split.region, accepted.corners) > 0
        tile_test = splits.in_region(split.region, tiles.centers)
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


def _footprint_geometry(corners, qmap, groups, multi):
    """Footprint polygons: in the dataset CRS, or lon/lat for a multi-map dataset (docs/formats.md)."""
    if not multi:
        return corner_polygons(corners), groups[0].info.crs_wkt
    lonlat = corners.copy()
    for g in groups:
        sel = qmap == g.info.name
        if sel.any():
            lonlat[sel, :, 0], lonlat[sel, :, 1] = dataset_to_lonlat(corners[sel, :, 0], corners[sel, :, 1],
                                                                     g.info.crs_wkt)
    return corner_polygons(lonlat), lonlat_wkt()


def _write_tables(ds, poses, accepted: Accepted, split: Split, pairs, tiles, tile_table, options, groups) -> dict:
    """queries, pairs and rejects (each atomically); returns the counts for the manifest."""
    keep, location, qmap = accepted.rows, accepted.location, accepted.qmap
    multi = qmap is not None
    n = len(keep)
    query_id = np.array([Path(poses.image[i]).stem for i in keep], dtype=object)
    side = np.where(split.test, "test", "train")
    label = Thresholds(options.pos, options.semi).label(pairs.iou)
    n_pos = np.bincount(pairs.query[label == "positive"], minlength=n)
    n_semi = np.bincount(pairs.query[label == "semipositive"], minlength=n)
    poly, crs_wkt = _footprint_geometry(accepted.corners, qmap, groups, multi)
    cols = {
        "query_id": query_id.astype(str),
        "image": poses.image[keep].astype(str),
        **({"map": qmap.astype(str)} if multi else {}),
        "row": (keep + 1).astype(np.int64),
        "pose_digest": poses.digest[keep].astype(str),
        "cam_x": poses.x[keep],
        "cam_y": poses.y[keep],
        "alt": poses.alt[keep],
        "roll": poses.roll[keep],
        "pitch": poses.pitch[keep],
        "yaw": poses.yaw[keep],
        "hfov": poses.hfov[keep],
        "vfov": poses.vfov[keep],
    }
    fx, fy, cx, cy = resolve_intrinsics(poses.fx[keep], poses.fy[keep], poses.cx[keep], poses.cy[keep],
                                        poses.hfov[keep], poses.vfov[keep], poses.width[keep], poses.height[keep])
    cols.update(
        fx=fx, fy=fy, cx=cx, cy=cy,
        width=poses.width[keep].astype(np.int32), height=poses.height[keep].astype(np.int32),
        loc_x=location[:, 0], loc_y=location[:, 1], footprint_area=accepted.areas,
        in_map_share=accepted.in_map, split=side,
        n_positive=n_pos.astype(np.int32), n_semipositive=n_semi.astype(np.int32),
    )
    if poses.lat is not None:
        cols["lat"], cols["lon"] = poses.lat[keep], poses.lon[keep]
    for k, name in enumerate(CORNER_NAMES):
        cols[f"corner_{name}_x"] = accepted.corners[:, k, 0]
        cols[f"corner_{name}_y"] = accepted.corners[:, k, 1]
    write_table(ds.path / QUERIES, cols, geometry=poly, geometry_column="footprint", crs_wkt=crs_wkt)

    tile_ids = np.asarray(tile_table.column("tile_id").to_pylist(), dtype=object)
    centers = tiles.centers[pairs.tile]
    dist = np.hypot(location[pairs.query, 0] - centers[:, 0], location[pairs.query, 1] - centers[:, 1])
    write_table(
        ds.path / PAIRS,
        {
            "query_id": query_id[pairs.query].astype(str),
            "tile_id": tile_ids[pairs.tile].astype(str),
            "zoom": tiles.zoom[pairs.tile].astype(np.int16),
            "offset": tiles.offset[pairs.tile].astype(np.int16),
            "iou": pairs.iou,
            "label": label.astype(str),
            "distance": dist,
            "split": side[pairs.query].astype(str),
        },
    )
    refused = np.flatnonzero(~poses.ok)
    write_table(
        ds.path / REJECTS,
        {
            "row": (refused + 1).astype(np.int64),
            "image": pa.array([str(v) for v in poses.image[refused]], pa.string()),  # numpy text would stop at a NUL
            "reason": np.array([str(r) for r in poses.reason[refused]], dtype=str),
            "source": np.full(len(refused), str(poses.source)),
        },
    )
    has_pos = n_pos > 0
    return {
        "queries_in": len(poses),
        "queries": n,
        "refused": int(len(refused)),
        "pairs": int(len(pairs.query)),
        "positive_pairs": int((label == "positive").sum()),
        "semipositive_pairs": int((label == "semipositive").sum()),
        "queries_per_split": {s: int((side == s).sum()) for s in ("train", "test")},
        "without_positive": {s: int(((side == s) & ~has_pos).sum()) for s in ("train", "test")},
    }
