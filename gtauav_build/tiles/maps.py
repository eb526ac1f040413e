"""Datasets of several satellite maps (one per flight, as in UAV-VisLoc).

Each map keeps its own metric CRS (maps hundreds of kilometres apart lie in
different UTM zones) and is tiled as a dataset of its own under
DATASET/maps/NAME/ (so resume and --overwrite work per map). The dataset's
tiles.parquet is then the union of the maps' tables:
- ``map`` names the map; ``tile_id`` is ``NAME/{zoom}_{offset}_{x}_{y}`` and
  ``path`` is relative to DATASET (``maps/NAME/satellite/...``);
- minx..maxy, center_x/y and gsd stay in metres of the tile's own map CRS;
- the geometry column is in lon/lat (OGC:CRS84): GeoParquet allows one CRS
  per column, and lon/lat places every map correctly in QGIS or DuckDB.
dataset.json's "tiles" section says ``"kind": "multi-map"`` and lists each
map's CRS and grid under "maps".
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely

from ..errors import DatasetError, UsageError
from ..geo.crs import dataset_to_lonlat
from ..tables.format import TABLES, write_dataset_table
from ..tables.geoparquet import read_table
from ..tables.manifest import begin_section, commit_section, read_manifest
from .grid import TileGrid

MAPS_DIR = "maps"
TILES_TABLE = TABLES["tiles"].file
MAP_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_")


def lonlat_wkt() -> str:
    """WGS 84 longitude/latitude (OGC:CRS84, lon first) as WKT."""
    from pyproj import CRS

    return CRS.from_user_input("OGC:CRS84").to_wkt()


@dataclass
class MapInfo:
    """One map of a dataset: its name (None for a single-map dataset), CRS and tile grid."""

    name: str | None
    crs_wkt: str | None
    grid: TileGrid


def is_multi_map(manifest: dict) -> bool:
    """True when the manifest describes several maps."""
    return manifest.get("tiles", {}).get("kind") == "multi-map"


def dataset_maps(manifest: dict) -> list[MapInfo]:
    """The maps of a dataset, in manifest order; a single-map dataset gives one with name None."""
    section = manifest.get("tiles") or {}
    if is_multi_map(manifest):
        return [MapInfo(name, m.get("crs_wkt"), TileGrid.from_dict(m["grid"])) for name, m in section["maps"].items()]
    if "grid" not in section:
        raise DatasetError("dataset.json's tiles section has no grid; run `gtauav tile` first")
    return [MapInfo(None, section.get("crs_wkt"), TileGrid.from_dict(section["grid"]))]


def check_map_name(name: str) -> str:
    """``name`` when it is a valid map name (letters, digits, '-', '_'); else a UsageError."""
    if not name or set(name) - MAP_NAME_CHARS:
        raise UsageError(f"map name {name!r}: use letters, digits, '-' and '_' only")
    return name


def map_dir(dataset: Path, name: str) -> Path:
    """DATASET/maps/NAME/, where one map is tiled."""
    return Path(dataset) / MAPS_DIR / check_map_name(name)


def combine_maps(dataset: Path, names: list[str]) -> dict:
    """Write DATASET/tiles.parquet and the multi-map "tiles" section from tiled maps/NAME/ datasets."""
    dataset = Path(dataset)
    if len(set(names)) != len(names):
        raise UsageError(f"map names repeat: {names}")
    maps, columns, geoms = {}, [], []
    for name in names:
        sub = map_dir(dataset, name)
        man = read_manifest(sub, required=True)
        section = man.get("tiles", {})
        if section.get("status") != "complete":
            raise DatasetError(f"{sub}: the map is not tiled completely; rerun the import to resume it")
        crs_wkt = section.get("crs_wkt")
        if not crs_wkt:
            raise DatasetError(f"{sub}: a map of a multi-map dataset needs a CRS (local frames cannot be combined)")
        table = read_table(sub / TILES_TABLE, ("tile_id", "path", "minx", "miny", "maxx", "maxy"), f"map {name} tile table")
        cols = {c: table.column(c) for c in table.column_names if c != "geometry"}
        n = table.num_rows
        cols["tile_id"] = pa.array([f"{name}/{t}" for t in table.column("tile_id").to_pylist()])
        cols["path"] = pa.array([f"{MAPS_DIR}/{name}/{p}" for p in table.column("path").to_pylist()])
        cols["map"] = pa.array([name] * n)
        columns.append(pa.table(cols))
        # tile corners to lon/lat; a UTM square is a slightly skewed quadrilateral there
        b = np.stack([table.column(c).to_numpy() for c in ("minx", "miny", "maxx", "maxy")], -1)
        xs = b[:, [0, 2, 2, 0, 0]]
        ys = b[:, [3, 3, 1, 1, 3]]
        lon, lat = dataset_to_lonlat(xs, ys, crs_wkt)
        geoms.append(shapely.polygons(np.stack([lon, lat], -1)))
        maps[name] = {"dir": f"{MAPS_DIR}/{name}", "crs_wkt": crs_wkt, "grid": section["grid"],
                      "mosaic": section.get("mosaic"), "tiles_per_zoom": section.get("tiles_per_zoom"),
                      "tile_count": n}
    merged = pa.concat_tables(columns, promote_options="default")
    versions = "".join(str(read_manifest(map_dir(dataset, n))["tiles"].get("version")) for n in names)
    begin_section(dataset, "tiles", {"kind": "multi-map", "maps": maps, "crs_wkt": None,
                                     "version": hashlib.sha1(versions.encode()).hexdigest()},  # new when a map is
                  crs_wkt=lonlat_wkt())
    write_dataset_table(dataset, "tiles", {c: merged.column(c) for c in merged.column_names},
                        geometry=np.concatenate(geoms), crs_wkt=lonlat_wkt())
    per_zoom: dict[str, int] = {}
    for m in maps.values():
        for z, c in (m["tiles_per_zoom"] or {}).items():
            per_zoom[z] = per_zoom.get(z, 0) + c
    return commit_section(dataset, "tiles", {"tiles_per_zoom": per_zoom, "tile_count": merged.num_rows})
