"""`gtauav pair`: poses -> footprints -> pairs -> split -> tables.

Outputs (docs/formats.md): queries.parquet, pairs.parquet, rejects.parquet
and the "pairing" section of dataset.json. The section is marked
"in-progress" before the tables are replaced and "complete" after, so a
reader can tell a finished set from an interrupted one; each table is itself
written atomically.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely

from ..errors import DatasetError, InputError, UsageError
from ..geo.camera import resolve_intrinsics
from ..geo.crs import dataset_to_lonlat, lonlat_to_dataset
from ..geo.footprint import CORNER_NAMES, corner_polygons, footprints
from ..log import get_logger
from ..tables.flags import read_flags
from ..tables.geoparquet import read_table, write_table
from ..tables.lock import locked
from ..tables.manifest import file_fingerprint, read_manifest, update_section
from ..tiles.maps import MapInfo, dataset_maps, is_multi_map, lonlat_wkt
from . import splits
from .iou import polygon_area
from .pairs import PairArrays, TileIndex, pair_footprints
from .poses import CameraDefaults, Poses, load_poses

log = get_logger("pair")

QUERIES, PAIRS, REJECTS = "queries.parquet", "pairs.parquet", "rejects.parquet"


@dataclass
class PairOptions:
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
        if not 0.0 <= self.semi < self.pos <= 1.0:
            raise UsageError(f"--semi {self.semi} and --pos {self.pos}: need 0 <= semi < pos <= 1")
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
    queries_in: int
    accepted: int
    refused: Counter
    pairs_by_label_zoom: Counter
    without_positive: dict[str, int]
    per_split: dict[str, int]
    dropped_cross_boundary: int
    seconds: float
    stage_seconds: dict[str, float]

    def lines(self) -> list[str]:
        out = [f"{self.queries_in} poses in, {self.accepted} accepted, {sum(self.refused.values())} refused"]
        for reason, n in self.refused.most_common():
            out.append(f"  refused {n}: {reason}")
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


def load_tile_groups(dataset: Path, exclude: set | None = None) -> tuple[list[TileGroup], dict, object]:
    """One TileGroup per map (one for a single-map dataset), the manifest, and the tile table."""
    manifest = read_manifest(dataset, required=True)
    section = manifest.get("tiles")
    if not section or section.get("status") != "complete":
        raise DatasetError(f"{dataset}: tiling is missing or unfinished; run `gtauav tile MOSAIC {dataset}` first")
    multi = is_multi_map(manifest)
    needed = ["tile_id", "zoom", "offset", "x", "y", "minx", "miny", "maxx", "maxy"] + (["map"] if multi else [])
    table = read_table(dataset / "tiles.parquet", needed, "tile index")
    if exclude:
        import pyarrow as pa
        import pyarrow.compute as pc

        table = table.filter(pc.invert(pc.is_in(table.column("tile_id"), value_set=pa.array(sorted(exclude)))))
    cols = {c: table.column(c).to_numpy() for c in ("zoom", "offset", "x", "y", "minx", "miny", "maxx", "maxy")}
    names = np.asarray(table.column("map").to_pylist(), dtype=object) if multi else None
    groups = []
    for info in dataset_maps(manifest):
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
    """Positions in each row's map CRS; refuse rows outside their map."""
    for g in groups:
        rows = (poses.map == g.info.name) if multi else np.ones(len(poses), bool)
        ok = poses.ok & rows
        if poses.lat is not None:
            x, y = lonlat_to_dataset(poses.lon[ok], poses.lat[ok], g.info.crs_wkt, str(poses.source))
            poses.x[ok], poses.y[ok] = x, y
        grid = g.info.grid
        minx, maxy = grid.origin_x, grid.origin_y
        maxx, miny = minx + grid.width_m, maxy - grid.height_m
        inside = (poses.x >= minx) & (poses.x <= maxx) & (poses.y >= miny) & (poses.y <= maxy)
        where = f" of map {g.info.name}" if multi else ""
        poses.refuse(
            rows & ~inside,
            lambda i: f"position ({poses.x[i]:.1f}, {poses.y[i]:.1f}) lies outside the mosaic{where} "
            f"[{minx:.1f}, {miny:.1f}, {maxx:.1f}, {maxy:.1f}]",
        )


def in_map_share(corners: np.ndarray, qmap, groups: list[TileGroup]) -> np.ndarray:
    """Share of each footprint's area on its map's mosaic (1 inside; footprints near an edge reach past it)."""
    share = np.ones(len(corners))
    for g in groups:
        sel = np.ones(len(corners), bool) if qmap is None else (qmap == g.info.name)
        if not sel.any():
            continue
        grid = g.info.grid
        box = shapely.box(grid.origin_x, grid.origin_y - grid.height_m, grid.origin_x + grid.width_m, grid.origin_y)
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


@locked("dataset")
def build_pairs(dataset: Path, poses_path: Path, options: PairOptions, overwrite: bool = False) -> PairSummary:
    options.validate()
    dataset = Path(dataset)
    t0 = time.perf_counter()
    stages: dict[str, float] = {}

    def stage(name, since):
        stages[name] = time.perf_counter() - since
        return time.perf_counter()

    flags = None
    if options.drop_flagged:
        flags = read_flags(dataset)
    groups, manifest, tile_table = load_tile_groups(dataset, exclude=flags["tile"] if flags else None)
    multi = is_multi_map(manifest)
    tiles = _TileColumns(tile_table)
    map_names = [g.info.name for g in groups]
    if not multi and options.test_maps is not None:
        raise UsageError("--test-maps needs a multi-map dataset (one tiled per flight, e.g. by `gtauav import visloc`)")
    if multi and options.test_region is not None:
        raise UsageError(f"{dataset} holds {len(groups)} maps: split it by map with --test-maps, not --test-region")
    record = options.record(poses_path)
    old = manifest.get("pairing")
    if old and old.get("status") in ("in-progress", "stale"):
        log.info(f"{dataset}: the previous pairing was {'interrupted' if old['status'] == 'in-progress' else 'stale'}; "
                 "pairing anew")
    if old and not overwrite and old.get("arguments") != record:
        raise DatasetError(
            f"{dataset}: already paired with other arguments; pass --overwrite to replace "
            f"{QUERIES}, {PAIRS} and {REJECTS}"
        )
    if options.zooms is not None:
        have = sorted(set(tiles.zoom.tolist()))
        missing = [z for z in options.zooms if z not in have]
        if missing:
            raise UsageError(f"--zooms {options.zooms}: level(s) {missing} were not tiled (tiled: {have})")
    t = stage("load tiles", t0)

    poses = load_poses(poses_path, options.camera)
    if multi:
        _check_maps(poses, groups)
    _positions(poses, groups, multi)
    if flags:
        stems = np.array([Path(n).stem in flags["query"] for n in poses.image])
        poses.refuse(stems, "flagged by `gtauav validate` (low texture); --drop-flagged leaves it out")
    t = stage("read poses", t)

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
    poses.refuse(in_map < options.min_in_map,
                 lambda i: f"only {100 * in_map[i]:.0f}% of the footprint lies on the mosaic (--min-in-map "
                           f"{options.min_in_map:g})")
    t = stage("footprints", t)

    region, region_desc, test_maps = None, None, None
    if options.split == "cross-area" and multi:
        test_maps = options.test_maps or splits.default_test_maps(map_names, options.test_fraction, options.seed)
        unknown = sorted(set(test_maps) - set(map_names))
        if unknown:
            raise UsageError(f"--test-maps {unknown}: not maps of {dataset} (maps: {', '.join(map_names)})")
        if set(test_maps) == set(map_names):
            raise UsageError(f"--test-maps names every map ({', '.join(map_names)}); leave at least one for training")
        region_desc = f"maps {', '.join(test_maps)}"
        # no footprint straddles: each pairs with its own map's tiles only
    elif options.split == "cross-area":
        crs_wkt = groups[0].info.crs_wkt
        if options.test_region is not None:
            region = splits.read_test_region(options.test_region, crs_wkt)
            region_desc = f"polygons from {options.test_region}"
        else:
            g = groups[0].info.grid
            mosaic = (g.origin_x, g.origin_y - g.height_m, g.origin_x + g.width_m, g.origin_y)
            region, region_desc = splits.default_test_region(mosaic)
        shapely.prepare(region)
        ok = np.flatnonzero(poses.ok)
        side = splits.footprint_sides(region, fp.corners[ok])
        straddle = np.zeros(len(poses), bool)
        straddle[ok[side == 0]] = True
        poses.refuse(straddle, "footprint straddles the cross-area boundary (it would overlap both splits)")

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
    areas = np.abs(polygon_area(corners))
    qmap = poses.map[keep] if multi else None
    pairs = _pair_groups(corners, areas, qmap, groups, options.semi, options.zooms)
    t = stage("pairing", t)

    location = corners.mean(axis=1)
    dropped = 0
    if test_maps is not None:
        test = np.isin(qmap, test_maps)
    elif region is None:
        test = splits.same_area(len(keep), options.test_fraction, options.seed)
    else:
        test = splits.footprint_sides(region, corners) > 0
        tile_test = splits.in_region(region, tiles.centers)
        leak = ~test[pairs.query] & tile_test[pairs.tile]
        dropped = int(leak.sum())
        pairs.query, pairs.tile, pairs.iou = pairs.query[~leak], pairs.tile[~leak], pairs.iou[~leak]
    if not len(pairs.query):
        raise DatasetError(
            f"{dataset}: no footprint overlaps any tile with IoU > {options.semi}; check the poses' "
            "positions, the camera, and --zooms (footprints far larger or smaller than every tile level never pair)"
        )
    t = stage("split", t)

    tiles_version = manifest["tiles"].get("version")  # readers refuse these pairs once the tiles change
    poses_fingerprint = file_fingerprint(poses_path)
    update_section(dataset, "pairing", {"arguments": record, "status": "in-progress", "tiles_version": tiles_version,
                                        "poses_fingerprint": poses_fingerprint})
    summary = _write_outputs(dataset, poses, keep, fp, corners, areas, in_map[keep], location, test, pairs, tiles,
                             tile_table, options, groups, multi)
    section = {
        "arguments": record,
        "status": "complete",
        "tiles_version": tiles_version,
        "poses_fingerprint": poses_fingerprint,
        "thresholds": {"positive": f"iou > {options.pos}", "semipositive": f"{options.semi} < iou <= {options.pos}"},
        "split": {"kind": options.split, "test_region": region_desc,
                  "test_region_wkt": None if region is None else region.wkt, "test_maps": test_maps,
                  "seed": options.seed},
        "counts": summary,
        "dropped_cross_boundary_pairs": dropped,
    }
    update_section(dataset, "pairing", section)
    stage("write", t)

    labels = np.where(pairs.iou > options.pos, "positive", "semipositive")
    by = Counter(zip(labels.tolist(), tiles.zoom[pairs.tile].tolist()))
    return PairSummary(
        queries_in=len(poses),
        accepted=len(keep),
        refused=Counter(_reason_kind(r) for r in poses.reason[~poses.ok]),
        pairs_by_label_zoom=by,
        without_positive=summary["without_positive"],
        per_split=summary["queries_per_split"],
        dropped_cross_boundary=dropped,
        seconds=time.perf_counter() - t0,
        stage_seconds=stages,
    )


def _reason_kind(reason: str) -> str:
    """Group reasons for the summary: drop the row-specific numbers."""
    import re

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


def _write_outputs(dataset, poses, keep, fp, corners, areas, in_map, location, test, pairs, tiles, tile_table,
                   options, groups, multi):
    n = len(keep)
    query_id = np.array([Path(poses.image[i]).stem for i in keep], dtype=object)
    split = np.where(test, "test", "train")
    label = np.where(pairs.iou > options.pos, "positive", "semipositive")
    n_pos = np.bincount(pairs.query[label == "positive"], minlength=n)
    n_semi = np.bincount(pairs.query[label == "semipositive"], minlength=n)
    qmap = poses.map[keep] if multi else None
    poly, crs_wkt = _footprint_geometry(corners, qmap, groups, multi)
    cols = {
        "query_id": query_id.astype(str),
        "image": poses.image[keep].astype(str),
        **({"map": qmap.astype(str)} if multi else {}),
        "row": (keep + 1).astype(np.int64),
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
        loc_x=location[:, 0], loc_y=location[:, 1], footprint_area=areas,
        in_map_share=in_map, split=split,
        n_positive=n_pos.astype(np.int32), n_semipositive=n_semi.astype(np.int32),
    )
    if poses.lat is not None:
        cols["lat"], cols["lon"] = poses.lat[keep], poses.lon[keep]
    for k, name in enumerate(CORNER_NAMES):
        cols[f"corner_{name}_x"] = corners[:, k, 0]
        cols[f"corner_{name}_y"] = corners[:, k, 1]
    write_table(dataset / QUERIES, cols, geometry=poly, geometry_column="footprint", crs_wkt=crs_wkt)

    tile_ids = np.asarray(tile_table.column("tile_id").to_pylist(), dtype=object)
    centers = tiles.centers[pairs.tile]
    dist = np.hypot(location[pairs.query, 0] - centers[:, 0], location[pairs.query, 1] - centers[:, 1])
    write_table(
        dataset / PAIRS,
        {
            "query_id": query_id[pairs.query].astype(str),
            "tile_id": tile_ids[pairs.tile].astype(str),
            "zoom": tiles.zoom[pairs.tile].astype(np.int16),
            "offset": tiles.offset[pairs.tile].astype(np.int16),
            "iou": pairs.iou,
            "label": label.astype(str),
            "distance": dist,
            "split": split[pairs.query].astype(str),
        },
    )
    refused = np.flatnonzero(~poses.ok)
    write_table(
        dataset / REJECTS,
        {
            "row": (refused + 1).astype(np.int64),
            "image": poses.image[refused].astype(str),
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
        "queries_per_split": {s: int((split == s).sum()) for s in ("train", "test")},
        "without_positive": {s: int(((split == s) & ~has_pos).sum()) for s in ("train", "test")},
    }
