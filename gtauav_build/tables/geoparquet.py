"""Parquet tables with GeoParquet 1.1 ``geo`` metadata, written atomically.

Geometry columns hold WKB, so geopandas, QGIS and DuckDB open the tables
directly. A dataset in a local metric frame (a game map) writes ``"crs": null``,
which GeoParquet defines as "unknown CRS" (an absent key would mean WGS84).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from ..errors import InputError, one_line
from .atomic import atomic_path

GEOPARQUET_VERSION = "1.1.0"
ROW_GROUP = 1 << 20  # rows in a row group: pyarrow's own default, spelled here so that TableStream keeps it


def crs_projjson(crs_wkt: str | None) -> dict | None:
    """The CRS as PROJJSON for GeoParquet's metadata; None for a local frame."""
    if not crs_wkt:
        return None
    from pyproj import CRS

    return CRS.from_wkt(crs_wkt).to_json_dict()


@dataclass
class EncodedGeometry:
    """A geometry column written as WKB already, with what its GeoParquet metadata needs."""

    wkb: pa.Array  # binary, a row per geometry (null where missing)
    types: list[int]  # shapely type ids present
    bbox: list[float] | None  # minx, miny, maxx, maxy over them (None: none present)


def encode_geometry(blocks: Iterable[np.ndarray]) -> EncodedGeometry:
    """Shapely geometries as WKB, given a block at a time so that only one block of GEOS objects is alive (a
    million footprint polygons at once held 0.9 GB).

    Args:
        blocks: arrays of shapely geometries (None allowed), in row order.

    Returns:
        The EncodedGeometry: the same bytes as shapely.to_wkb of all rows at once.
    """
    chunks, types, boxes = [], set(), []
    for geometries in blocks:
        chunks.append(pa.array(shapely.to_wkb(geometries).tolist(), type=pa.binary()))
        present = geometries[~shapely.is_missing(geometries)]  # nulls (e.g. imported queries) carry no shape
        types |= set(shapely.get_type_id(present).tolist())
        if len(present):
            b = shapely.bounds(present)
            boxes.append([np.nanmin(b[:, 0]), np.nanmin(b[:, 1]), np.nanmax(b[:, 2]), np.nanmax(b[:, 3])])
    wkb = pa.concat_arrays(chunks) if chunks else pa.array([], pa.binary())
    return EncodedGeometry(wkb, sorted(types), _union_box(boxes))


def _union_box(boxes: list) -> list[float] | None:
    """The box around boxes (minx, miny, maxx, maxy each); None for none."""
    if not len(boxes):
        return None
    box = np.array(boxes)
    return [float(np.nanmin(box[:, 0])), float(np.nanmin(box[:, 1])), float(np.nanmax(box[:, 2])),
            float(np.nanmax(box[:, 3]))]


def merge_geometry(parts: list[EncodedGeometry]) -> EncodedGeometry:
    """The types and bounding box of several blocks' geometry together (no WKB): what GeoParquet's metadata says
    of the whole column when the blocks are written one after another."""
    return EncodedGeometry(None, sorted({t for p in parts for t in p.types}),
                           _union_box([p.bbox for p in parts if p.bbox is not None]))


POLYGON = 3  # the WKB (and shapely) type id of a polygon


def polygon_wkb(rings: np.ndarray) -> EncodedGeometry:
    """Simple polygons (one ring each, all with as many vertices) as WKB, written straight from the coordinates:
    the bytes shapely.to_wkb gives their shapely.polygons, without a GEOS or Python object a polygon (a million
    footprints in 93 MB instead of 0.4 GB of intermediates, and faster).

    Args:
        rings: (n, k, 2) each polygon's vertices in order, finite; the ring is closed here.

    Returns:
        The EncodedGeometry: little-endian WKB (byte order, type, one ring, k + 1 points, x y pairs), the types
        present and the bounding box (the coordinates' extremes, as GEOS's envelope).
    """
    n, k = rings.shape[:2]
    record = np.dtype([("order", "u1"), ("type", "<u4"), ("rings", "<u4"), ("points", "<u4"),
                       ("xy", "<f8", (k + 1, 2))])
    if n * record.itemsize >= 1 << 31:  # Arrow's binary offsets are 32-bit
        raise ValueError(f"{n} polygons of {k} vertices exceed 2 GB of WKB; encode them in blocks")
    out = np.empty(n, record)
    out["order"], out["type"], out["rings"], out["points"] = 1, POLYGON, 1, k + 1
    out["xy"][:, :k], out["xy"][:, k] = rings, rings[:, 0]
    offsets = np.arange(n + 1, dtype=np.int32) * record.itemsize
    wkb = pa.Array.from_buffers(pa.binary(), n, [None, pa.py_buffer(offsets), pa.py_buffer(out)])
    bbox = ([float(np.nanmin(rings[..., 0])), float(np.nanmin(rings[..., 1])), float(np.nanmax(rings[..., 0])),
             float(np.nanmax(rings[..., 1]))] if n else None)
    return EncodedGeometry(wkb, [POLYGON] if n else [], bbox)


def geo_metadata(geometries, column: str, crs_wkt: str | None) -> dict:
    """GeoParquet 1.1 "geo" metadata for a WKB geometry column.

    Args:
        geometries: shapely geometries (None allowed), or their EncodedGeometry: for the bounding box and types.
        column: the geometry column's name (the primary column).
        crs_wkt: its CRS, or None for a local metric frame ("crs": null).

    Returns:
        The metadata as a dict, ready for json.dumps.
    """
    enc = geometries if isinstance(geometries, EncodedGeometry) else encode_geometry([geometries])
    names = {0: "Point", 1: "LineString", 3: "Polygon", 6: "MultiPolygon"}
    meta = {
        "encoding": "WKB",
        "geometry_types": [names.get(t, "Unknown") for t in enc.types],
        "crs": crs_projjson(crs_wkt),
    }
    if enc.bbox is not None:
        meta["bbox"] = enc.bbox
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
        geometry: shapely geometries (or their EncodedGeometry), stored as WKB in ``geometry_column`` with
            GeoParquet metadata.
        geometry_column: its name.
        crs_wkt: the geometry's CRS (None: a local metric frame).
        schema: the pyarrow schema to write with, when the columns' own types are not the ones wanted.
        extra_metadata: key -> text added to the file's metadata.
    """
    arrays = dict(columns)
    if geometry is not None:
        geometry = geometry if isinstance(geometry, EncodedGeometry) else encode_geometry([geometry])
        arrays[geometry_column] = geometry.wkb
    table = pa.table(arrays) if schema is None else pa.table(arrays, schema=schema)
    table = table.replace_schema_metadata(file_metadata(table.schema, geometry, geometry_column, crs_wkt,
                                                        extra_metadata))
    with atomic_path(Path(path)) as tmp:
        pq.write_table(table, tmp, compression="zstd", row_group_size=ROW_GROUP)


def file_metadata(schema: pa.Schema, geometry: EncodedGeometry | None, geometry_column: str, crs_wkt: str | None,
                  extra_metadata: Mapping[str, str] | None) -> dict:
    """The Parquet file's key-value metadata: the schema's own, GeoParquet's "geo" and ``extra_metadata``.

    Args:
        schema: the table's schema.
        geometry: the geometry column's summary (types, bounding box), or None without one.
        geometry_column: its name.
        crs_wkt: its CRS.
        extra_metadata: key -> text to add.

    Returns:
        bytes -> bytes, for replace_schema_metadata.
    """
    metadata = dict(schema.metadata or {})
    if geometry is not None:
        metadata[b"geo"] = json.dumps(geo_metadata(geometry, geometry_column, crs_wkt)).encode()
    for key, value in (extra_metadata or {}).items():
        metadata[key.encode()] = value.encode()
    return metadata


class TableStream:
    """A Parquet table (zstd) written a piece at a time and renamed into place at the end, with the bytes
    write_table gives all the pieces at once: rows are held back until they fill a row group, and each row group
    is written from one contiguous copy (as write_table slices one table).

    Use as a context manager: :meth:`close` finishes the temporary file; leaving the block renames it onto the
    target, or removes it on an error.
    """

    def __init__(self, path: Path, schema: pa.Schema):
        self.path, self.schema = Path(path), schema
        self._atomic = atomic_path(self.path)
        self._writer = None
        self._pending: list[pa.Table] = []
        self._rows = self._groups = 0

    def __enter__(self) -> "TableStream":
        self._writer = pq.ParquetWriter(self._atomic.__enter__(), self.schema, compression="zstd")
        return self

    def write(self, table: pa.Table) -> None:
        """Add rows (a table of the stream's columns)."""
        self._pending.append(table)
        self._rows += table.num_rows
        while self._rows >= ROW_GROUP:
            group, need = [], ROW_GROUP
            while need:
                piece = self._pending.pop(0)
                if piece.num_rows > need:  # the rest waits for the next group
                    self._pending.insert(0, piece.slice(need))
                    piece = piece.slice(0, need)
                group.append(piece)
                need -= piece.num_rows
            self._rows -= ROW_GROUP
            self._write_group(group)

    def _write_group(self, pieces: list[pa.Table]) -> None:
        """One row group from ``pieces`` (which this takes over), copied into one contiguous table a column at a
        time, each column of the pieces let go once copied: a row group of a million queries is 0.5 GB, and two
        of it at once was the pairing's peak."""
        columns = []
        for field in self.schema:
            chunks = [chunk for piece in pieces for chunk in piece.column(field.name).chunks]
            columns.append(pa.concat_arrays(chunks) if chunks else pa.array([], field.type))
            pieces[:] = [piece.drop_columns([field.name]) for piece in pieces]  # in place: the caller's list too
        self._writer.write_table(pa.Table.from_arrays(columns, schema=self.schema), row_group_size=ROW_GROUP)
        self._groups += 1

    def close(self) -> None:
        """Write the last rows (an empty table gets its one empty row group, as write_table gives it) and the
        footer."""
        if self._writer is None:
            return
        if self._rows or not self._groups:
            pending, self._pending = self._pending, []
            self._write_group(pending)
        self._writer.close()
        self._writer, self._pending = None, []

    def __exit__(self, kind, error, trace) -> bool:
        if kind is None:
            self.close()
        elif self._writer is not None:
            self._writer.close()
        return self._atomic.__exit__(kind, error, trace)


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
