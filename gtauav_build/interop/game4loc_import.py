"""Import the official GTA-UAV release into our tables (`gtauav import game4loc ROOT DATASET`).

GTA-UAV's map is 24576 px at 0.45 location units per pixel (11,059.2 units
square); a tile at zoom z spans tile_px = 24576 / 2**z map pixels and its centre
is tile_px * (x + 1/2 + offset/256) * 0.45 east and likewise south of the map's
north-west corner. In our dataset that corner is the origin, x grows east and
y north, so a GTA location (gx, gy) becomes (gx, -gy) and `export game4loc`
maps it back exactly.

What the release does not give is left empty: no camera position or field of
view, so queries carry no footprint (NaN corners, null geometry); the pairs
and IoU weights are taken as given, not recomputed. The original
drone_metadata is kept verbatim (queries.source_metadata, JSON) so an export
reproduces it. Tiles are linked, not copied: DATASET/satellite and
DATASET/drone point at ROOT's folders.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..dataset import unsafe_name
from ..errors import DatasetError, InputError, UsageError
from ..tables.format import write_dataset_table
from ..tables.labels import POSITIVE, SEMIPOSITIVE
from ..tables.lock import locked
from ..tables.manifest import begin_section, commit_section, read_manifest
from ..tiles.grid import TILE_SUFFIXES, TileGrid, parse_tile_name
from ..tiles.pyramid import write_tiles_table


def parse_gta_tile(name: str, path: Path) -> tuple[int, int, int, int]:
    """(zoom, offset, x, y) of a GTA-UAV tile name (either naming), or an InputError naming ``path``."""
    try:
        return parse_tile_name(name, allow_short=True)
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None


@locked("dataset")
def import_game4loc(root: Path, dataset: Path, kind: str = "same-area", map_px: int = 24576, map_gsd: float = 0.45,
                    tile_size: int = 256, overwrite: bool = False) -> ImportSummary:
    """`gtauav import game4loc`: GTA-UAV's release as our dataset (module doc for the frame).

    Args:
        root: the release (meta files, satellite/, drone/images/).
        dataset: the dataset to write; its writer lock is held. The images are linked, not copied.
        kind: which split's meta files: same-area or cross-area.
        map_px: the game map's side in pixels.
        map_gsd: location units per map pixel.
        tile_size: the tiles' side in pixels.
        overwrite: replace a dataset already there (a real satellite/ or drone/ folder is never deleted).

    Returns:
        The ImportSummary.

    Raises:
        InputError, DatasetError, UsageError: naming the file, entry or what is in the way; a refused import
            changes nothing.
    """
    root, dataset = Path(root), Path(dataset)
    metas, sat = _release_files(root, kind)
    before = read_manifest(dataset)
    if before and not overwrite:
        raise DatasetError(f"{dataset} already holds a dataset; pass --overwrite to replace it")
    extent = map_px * map_gsd
    grid = TileGrid(0.0, 0.0, extent, extent, tile_size)
    tiles = _scan_tiles(sat)
    queries, pairs = [], []
    for split, path in metas.items():
        q, p = _read_meta(path, split, root, sat, tiles)
        queries += q
        pairs += p
    links = dataset.resolve() != root.resolve()  # link the images, never copy them
    if links:
        for name in ("satellite", "drone"):  # every refusal before the first change: a refused import changes nothing
            _check_link(dataset / name, overwrite)
    dataset.mkdir(parents=True, exist_ok=True)
    # a new tiles version: the old pairs (if any) are refused as stale from here until the new ones are in place
    begin_section(dataset, "tiles", {"crs_wkt": None, "arguments": {"imported_from": str(root), "map_px": map_px,
                                                                     "map_gsd": map_gsd}}, crs_wkt=None)
    if links:
        _link(dataset / "satellite", sat, overwrite)
        _link(dataset / "drone", root / "drone", overwrite)
    _write_tiles(dataset, grid, tiles)
    begin_section(dataset, "pairing", {"arguments": {"imported_from": str(root), "kind": kind}},
                  inputs={f"meta_{s}": p for s, p in metas.items()})
    _write_queries_and_pairs(dataset, grid, tiles, queries, pairs)
    n_pos = sum(p.label == POSITIVE for p in pairs)
    commit_section(dataset, "pairing", {
        "thresholds": {POSITIVE: "as given by GTA-UAV", SEMIPOSITIVE: "as given by GTA-UAV"},
        "split": {"kind": kind, "test_region": "from the GTA-UAV meta files", "test_region_wkt": None, "seed": None},
        "counts": {"queries": len(queries), "pairs": len(pairs), "positive_pairs": n_pos,
                   "semipositive_pairs": len(pairs) - n_pos,
                   "queries_per_split": {s: sum(q.split == s for q in queries) for s in ("train", "test")}},
    })
    return ImportSummary(dataset, len(tiles), len(queries), len(pairs))


@dataclass
class ImportSummary:
    """What an import of GTA-UAV wrote: tiles, queries (drone images) and pairs."""

    dataset: Path
    tiles: int
    queries: int
    pairs: int

    def lines(self) -> list[str]:
        """The summary `gtauav import game4loc` prints."""
        return [f"{self.dataset}: {self.tiles} tiles, {self.queries} queries, {self.pairs} pairs"]


@dataclass
class _Tile:
    zoom: int
    offset: int
    x: int
    y: int
    path: str  # relative to the dataset: satellite/NAME


@dataclass
class _Query:
    query_id: str
    image: str
    split: str
    loc_x: float
    loc_y: float
    alt: float
    meta: dict


@dataclass
class _Pair:
    query_id: str
    tile_id: str
    iou: float
    label: str
    split: str


def _release_files(root: Path, kind: str) -> tuple[dict[str, Path], Path]:
    """The split's train/test meta files and the satellite folder, or the error naming what is missing."""
    if kind not in ("same-area", "cross-area"):
        raise UsageError(f"--split {kind!r}: choose same-area or cross-area")
    metas = {s: root / f"{kind}-drone2sate-{s}.json" for s in ("train", "test")}
    for p in metas.values():
        if not p.exists():
            raise InputError(f"{p} not found: ROOT must hold the GTA-UAV meta files ({kind}-drone2sate-train/test.json)")
    sat = root / "satellite"
    if not sat.is_dir():
        raise InputError(f"{sat} not found: ROOT must hold the satellite/ tiles")
    return metas, sat


def _scan_tiles(sat: Path) -> dict[str, _Tile]:
    """Every tile image in ``sat`` by its id (the file name's stem), in name order."""
    tiles = {}
    for name in sorted(os.listdir(sat)):
        if not name.lower().endswith(TILE_SUFFIXES):
            continue
        stem = Path(name).stem
        if stem in tiles:
            raise InputError(f"{sat}: {name} and {Path(tiles[stem].path).name} are one tile id ({stem}); keep one")
        tiles[stem] = _Tile(*parse_gta_tile(name, sat / name), f"satellite/{name}")
    if not tiles:
        raise InputError(f"{sat}: no tile images")
    return tiles


def _read_meta(path: Path, split: str, root: Path, sat: Path, tiles: dict) -> tuple[list[_Query], list[_Pair]]:
    """The queries and pairs of one GTA-UAV meta file; a malformed entry is an error naming its number."""
    try:
        entries = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(entries, list):
        raise InputError(f"{path}: holds a {type(entries).__name__}, not the list of entries GTA-UAV meta files are")
    queries, pairs = [], []
    for i, e in enumerate(entries):
        where = f"{path}, entry {i + 1}"
        try:
            name = e["drone_img_name"]
            gx, gy = (float(v) for v in _listed(e, "drone_loc_x_y"))
            semi = [str(t) for t in _listed(e, "pair_pos_semipos_sate_img_list")]
            weights = [float(w) for w in _listed(e, "pair_pos_semipos_sate_weight_list")]
            pos = set(_listed(e, "pair_pos_sate_img_list"))
            meta = e.get("drone_metadata") or {}
            if not isinstance(name, str) or not isinstance(meta, dict):
                raise TypeError("drone_img_name must be text and drone_metadata an object")
            alt = float(meta.get("height", np.nan))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: missing or malformed field ({type(exc).__name__}: {exc}); "
                             "each entry needs drone_img_name, drone_loc_x_y [x, y] and the pair_* lists of "
                             "tile names and numeric weights") from exc
        if why := unsafe_name(name, "drone/images/"):
            raise InputError(f"{where}: drone_img_name {name!r} {why}")
        if not (np.isfinite([gx, gy]).all() and all(np.isfinite(weights))):
            raise InputError(f"{where}: drone_loc_x_y {[gx, gy]} or a weight is not a finite number")
        img_dir = root / str(e.get("drone_img_dir", "drone/images"))
        if why := unsafe_name(str(e.get("drone_img_dir", "drone/images")), "the release"):
            raise InputError(f"{where}: drone_img_dir {e.get('drone_img_dir')!r} {why}")
        if not (img_dir / name).exists():
            raise InputError(f"{where}: drone image {img_dir / name} does not exist")
        if len(semi) != len(weights):
            raise InputError(f"{where}: {len(semi)} tiles but {len(weights)} weights")
        qid = Path(name).stem
        queries.append(_Query(qid, name, split, gx, -gy, alt, meta))  # GTA's y grows south, ours north
        for tname, w in zip(semi, weights):
            stem = Path(tname).stem
            if stem not in tiles:
                parse_gta_tile(tname, path)  # a name that does not parse says so first
                raise InputError(f"{where}: tile {tname} is not in {sat}")
            pairs.append(_Pair(qid, stem, float(w), POSITIVE if tname in pos else SEMIPOSITIVE, split))
    return queries, pairs


def _listed(entry: dict, key: str) -> list:
    """entry[key], which must be a JSON list (a string would otherwise be read one character at a time)."""
    value = entry[key]
    if not isinstance(value, list):
        raise TypeError(f"{key} is {type(value).__name__} {str(value)[:40]!r}, not a list")
    return value


def _check_link(link: Path, overwrite: bool) -> None:
    """Refuse a DATASET/satellite or DATASET/drone that the import may not replace."""
    if link.is_symlink() and overwrite:
        return
    if link.is_symlink() or link.exists():
        fix = ("it is a real folder, never deleted: move it away or import into another folder" if overwrite
               else "pass --overwrite (a real folder there is never deleted)")
        raise DatasetError(f"{link} exists; {fix}")


def _link(link: Path, target: Path, overwrite: bool) -> None:
    """DATASET/satellite or DATASET/drone as a link to the release's folder (a real folder there is kept)."""
    _check_link(link, overwrite)
    if link.is_symlink():
        link.unlink()
    link.symlink_to(target.resolve(), target_is_directory=True)


def _write_tiles(dataset: Path, grid: TileGrid, tiles: dict) -> None:
    """tiles.parquet, and the manifest's tiles section committed."""
    rows = [(t.zoom, t.offset, t.x, t.y, t.path, 1.0) for t in tiles.values()]
    write_tiles_table(dataset, grid, rows, None)
    counts = {}
    for t in tiles.values():
        counts[str(t.zoom)] = counts.get(str(t.zoom), 0) + 1
    commit_section(dataset, "tiles", {"grid": grid.to_dict() | {"level0_extent": grid.extent},
                                      "tiles_per_zoom": counts, "tile_count": len(rows)})


def _write_queries_and_pairs(dataset: Path, grid: TileGrid, tiles: dict, queries: list[_Query],
                             pairs: list[_Pair]) -> None:
    """queries (no camera, so no footprint), pairs as given, and an empty rejects table."""
    n = len(queries)
    nan = np.full(n, np.nan)
    qcols = {
        "query_id": [q.query_id for q in queries],
        "image": [q.image for q in queries],
        "row": np.arange(1, n + 1),
        "cam_x": nan, "cam_y": nan,
        "alt": np.array([q.alt for q in queries]),
        "roll": nan, "pitch": nan, "yaw": nan,
        "loc_x": np.array([q.loc_x for q in queries]),
        "loc_y": np.array([q.loc_y for q in queries]),
        "split": [q.split for q in queries],
        "source_metadata": [json.dumps(q.meta) for q in queries],
    }
    write_dataset_table(dataset, "queries", qcols, geometry=np.array([None] * n, dtype=object), crs_wkt=None)
    loc = {q.query_id: (q.loc_x, q.loc_y) for q in queries}
    tile = [tiles[p.tile_id] for p in pairs]
    centers = np.array([grid.tile_bounds(t.zoom, t.offset, t.x, t.y).center for t in tile]).reshape(-1, 2)
    where = np.array([loc[p.query_id] for p in pairs]).reshape(-1, 2)
    write_dataset_table(dataset, "pairs", {
        "query_id": [p.query_id for p in pairs],
        "tile_id": [p.tile_id for p in pairs],
        "zoom": np.array([t.zoom for t in tile], dtype=np.int16),
        "offset": np.array([t.offset for t in tile], dtype=np.int16),
        "iou": np.array([p.iou for p in pairs], dtype=np.float64),
        "label": [p.label for p in pairs],
        "distance": np.hypot(where[:, 0] - centers[:, 0], where[:, 1] - centers[:, 1]),
        "split": [p.split for p in pairs],
    })
    write_dataset_table(dataset, "rejects", {"row": np.zeros(0, np.int64), "image": [], "reason": [], "source": []})
