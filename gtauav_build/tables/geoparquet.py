"""Parquet tables with GeoParquet 1.1 ``geo`` metadata, written atomically.

Geometry columns hold WKB, so geopandas, QGIS and DuckDB open the tables
directly. A dataset in a local metric frame (a game map) writes ``"crs": null``,
which GeoParquet defines as "unknown CRS" (an absent key would mean WGS84).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from ..errors import InputError, one_line
from .atomic import atomic_path

GEOPARQUET_VERSION = "1.1.0"


def crs_projjson(crs_wkt: str | None) -> dict | None:
    """The CRS as PROJJSON for GeoParquet's metadata; None for a local frame."""
    if not crs_wkt:
        return None
    from pyproj import CRS

    return CRS.from_wkt(crs_wkt).to_json_dict()


def geo_metadata(geometries: np.ndarray, column: str, crs_wkt: str | None) -> dict:
    """GeoParquet 1.1 "geo" metadata for a WKB geometry column.

    Args:
        geometries: shapely geometries (None allowed), for the bounding box and geometry types.
        column: the geometry column's name (the primary column).
        crs_wkt: its CRS, or None for a local metric frame ("crs": null).

    Returns:
        The metadata as a dict, ready for json.dumps.
    """
    geometries = geometries[~shapely.is_missing(geometries)]  # nulls (e.g. imported queries) carry no shape
    types = sorted({t for t in shapely.get_type_id(geometries).tolist()})
    names = {0: "Point", 1: "LineString", 3: "Polygon", 6: "MultiPolygon"}
    if len(geometries):
        bounds = shapely.bounds(geometries)
        bbox = [float(np.nanmin(bounds[:, 0])), float(np.nanmin(bounds[:, 1])),
                float(np.nanmax(bounds[:, 2])), float(np.nanmax(bounds[:, 3]))]
    else:
        bbox = None
    meta = {
        "encoding": "WKB",
        "geometry_types": [names.get(t, "Unknown") for t in types],
        "crs": crs_projjson(crs_wkt),
    }
    if bbox is not None:
        meta["bbox"] = bbox
    return {"version": GEOPARQUET_VERSION, "primary_column": column, "columns": {column: meta}}


def write_table(
    path: Path,
    columns: Mapping[str, object],
    *,
    geometry: np.ndarray | None = None,
    geometry_column: str = "geometry",
    crs_wkt: str | None = None,
    schema: pa.Schema | None = None,
    extra_metadata: Mapping[str, str] | None = None,
) -> None:
    """Write a Parquet table (zstd) atomically, with an optional GeoParquet geometry column.

    Args:
        path: the file to replace.
        columns: name -> values (numpy, list or pyarrow arrays).
        geometry: shapely geometries, stored as WKB in ``geometry_column`` with GeoParquet metadata.
        geometry_column: its name.
        crs_wkt: the geometry's CRS (None: a local metric frame).
        schema: the pyarrow schema to write with, when the columns' own types are not the ones wanted.
        extra_metadata: key -> text added to the file's metadata.
    """
    arrays = dict(columns)
    if geometry is not None:
        arrays[geometry_column] = pa.array(shapely.to_wkb(geometry).tolist(), type=pa.binary())
    table = pa.table(arrays) if schema is None else pa.table(arrays, schema=schema)
    metadata = dict(table.schema.metadata or {})
    if geometry is not None:
        metadata[b"geo"] = json.dumps(geo_metadata(geometry, geometry_column, crs_wkt)).encode()
    for key, value in (extra_metadata or {}).items():
        metadata[key.encode()] = value.encode()
    table = table.replace_schema_metadata(metadata)
    with atomic_path(Path(path)) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_table(path: Path, required: Sequence[str] = (), what: str = "table") -> pa.Table:
    """Read a Parquet table and check its columns.

    Args:
        path: the file.
        required: columns that must be present.
        what: what the table is, for the error.

    Returns:
        The pyarrow Table.

    Raises:
        DatasetError: the file does not read as Parquet, or lacks a required column (named).
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: {what} not found")
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several kinds
        raise InputError(f"{path}: cannot read as Parquet ({one_line(exc)}): the file is damaged or not Parquet") from None
    missing = [c for c in required if c not in table.column_names]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}; has {', '.join(table.column_names)}")
    return table


def read_geometry(table: pa.Table, column: str = "geometry") -> np.ndarray:
    """A WKB geometry column as shapely geometries (None where null)."""
    return shapely.from_wkb(np.asarray(table.column(column).to_pylist(), dtype=object))
