"""The dataset's tables, in one place: their file names, columns, types and meanings.

Every writer of a dataset table (tile, pair, both importers, validate) goes
through :func:`write_dataset_table`, which refuses a column the format does not
know, a missing required one, and casts each to its documented type; readers
check the kinds of the known columns (tables/schema.py). docs/formats.md's
column tables are :func:`markdown_table`'s output, and a test keeps them equal.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from .geoparquet import EncodedGeometry, TableStream, file_metadata, write_table


@dataclass(frozen=True)
class Columns:
    """One row of a format table: one or more columns of one type (``names`` as docs/formats.md spells them,
    e.g. ``x, y`` or ``corner_{tl,tr,br,bl}_{x,y}``); ``when`` says when they are written (None: always)."""

    names: str
    type: pa.DataType
    meaning: str
    when: str | None = None

    def expand(self) -> list[str]:
        """The column names this row stands for (``a_{x,y}`` stands for a_x and a_y)."""
        out = []
        for part in self.names.split(", "):
            pieces = [choice.split(",") if choice else [text] for text, choice in re.findall(r"([^{}]+)|\{([^}]*)\}", part)]
            out += ["".join(p) for p in itertools.product(*pieces)]
        return out


@dataclass(frozen=True)
class OpenColumns:
    """Columns a format names by rule rather than one by one (runs.parquet's grid factors and figures): how the
    docs name them, the types any of them may have, their meaning."""

    names: str
    types: tuple[pa.DataType, ...]
    meaning: str


@dataclass(frozen=True)
class TableFormat:
    """A dataset table: its file (relative to the dataset), columns, and geometry column (WKB, GeoParquet);
    ``open``: the columns it may hold besides (None: none)."""

    file: str
    columns: tuple[Columns, ...]
    geometry: Columns | None = None
    open: OpenColumns | None = None

    def fields(self) -> dict[str, Columns]:
        """Every column name (geometry left out) -> its row."""
        return {name: c for c in self.columns for name in c.expand()}

    def required(self) -> list[str]:
        """The columns every writer of this table writes."""
        return [name for name, c in self.fields().items() if c.when is None]


STR, F64, F32, I64, I32, I16 = pa.string(), pa.float64(), pa.float32(), pa.int64(), pa.int32(), pa.int16()
TYPE_NAMES = {F64: "float64", F32: "float32"}  # as numpy spells them; pyarrow says double and float
MULTI = "only in datasets of several maps"
TERRAIN = "only with `pair --dem`"
PAIRED = "not from `import game4loc` (its release has no camera)"

TILES = TableFormat("tiles.parquet", (
    Columns("tile_id", STR, "`{zoom}_{offset}_{x}_{y}` (the file name without extension); `NN/...` with several maps"),
    Columns("zoom", I16, "level z: the longer side of the mosaic is split into 2^z tiles"),
    Columns("offset", I16, "grid shift in level pixels (east and south)"),
    Columns("x, y", I32, "column from west, row from north"),
    Columns("path", STR, "relative to DATASET, e.g. `satellite/5_0_3_7.png`"),
    Columns("minx, miny, maxx, maxy", F64, "exact ground bounds, metres"),
    Columns("center_x, center_y", F64, "bounds centre, metres"),
    Columns("gsd", F64, "ground size of one tile pixel, metres"),
    Columns("valid_fraction", F32, "mean validity (alpha) of the tile's pixels, in (0, 1]"),
    Columns("map", STR, "the tile's map", when=MULTI),
), geometry=Columns("geometry", pa.binary(), "the bounds as a polygon"))

QUERIES = TableFormat("queries.parquet", (
    Columns("query_id", STR, "stem of the image name"),
    Columns("image", STR, "file name under drone/images/"),
    Columns("map", STR, "the query's map", when=MULTI),
    Columns("row", I64, "1-based data row in the pose file"),
    Columns("pose_digest", STR, "digest of the pose row as read (drone/renders.parquet): tells a view drawn from "
            "another pose", when=PAIRED),
    Columns("cam_x, cam_y", F64, "point under the camera, m (dataset CRS)"),
    Columns("alt, roll, pitch, yaw", F64, "pose (docs/conventions.md)"),
    Columns("hfov, vfov", F64, "field of view (NaN when given as intrinsics)", when=PAIRED),
    Columns("fx, fy, cx, cy", F64, "intrinsics in pixels (derived from the fov when not given)", when=PAIRED),
    Columns("width, height", I32, "image size", when=PAIRED),
    Columns("loc_x, loc_y", F64, "mean of the 4 projected corners (GTA-UAV's drone_loc_x_y)"),
    Columns("footprint_area", F64, "m^2", when=PAIRED),
    Columns("in_map_share", F64, "share of the footprint's area on its map's mosaic (1 inside; at least "
            "`--min-in-map`, 0.5 by default)", when=PAIRED),
    Columns("split", STR, "`train` or `test`"),
    Columns("n_positive, n_semipositive", I32, "pairs of this query per label", when=PAIRED),
    Columns("lat, lon", F64, "the pose's WGS84 position", when="only when the poses gave WGS84 positions"),
    Columns("alt_ref", STR, "what `alt` is measured from: `agl`, `asl` or `takeoff` (docs/terrain.md)", when=TERRAIN),
    Columns("cam_z, ground_z", F64, "the camera's height and the ground's under it, m in the DEM's datum",
            when=TERRAIN),
    Columns("corner_{tl,tr,br,bl}_{x,y}", F64, "the projected image corners", when=PAIRED),
    Columns("source_metadata", STR, "the release's drone_metadata, verbatim (JSON)", when="only from `import game4loc`"),
), geometry=Columns("footprint", pa.binary(), "the footprint polygon (GeoParquet primary column; null without "
                    "a camera)"))

PAIRS = TableFormat("pairs.parquet", (
    Columns("query_id, tile_id", STR, "keys into queries / tiles"),
    Columns("zoom, offset", I16, "the tile's level and grid offset"),
    Columns("iou", F64, "exact IoU of footprint and tile bounds (as given, for an imported release)"),
    Columns("label", STR, "`positive` (iou > pos) or `semipositive` (semi < iou <= pos)"),
    Columns("distance", F64, "query location to tile centre, m"),
    Columns("split", STR, "the query's split"),
))

REJECTS = TableFormat("rejects.parquet", (
    Columns("row", I64, "1-based data row in the pose file"),
    Columns("image", STR, "the row's image name (empty when it had none)"),
    Columns("reason", STR, "why the row was refused, with its values (docs/poses.md)"),
    Columns("source", STR, "the pose file"),
))

FLAGS = TableFormat("flags.parquet", (
    Columns("kind", STR, "`query` or `tile`"),
    Columns("id", STR, "the query_id or tile_id"),
    Columns("score", F64, "the texture score that flagged it"),
    Columns("reason", STR, "why it was flagged"),
    Columns("file", STR, "the flagged image, relative to the dataset (empty when none)"),
    Columns("file_size, file_mtime_ns", I64, "the image's size and modification time when flagged (-1: no file)"),
))

RENDERS = TableFormat("drone/renders.parquet", (
    Columns("image", STR, "the view's file in drone/images/"),
    Columns("pose_digest", STR, "16-hex digest of the pose row it was drawn from, as read (position, attitude, "
                                "intrinsics as fractions of the image)"),
    Columns("settings_digest", STR, "16-hex digest of what drew it: mosaic fingerprint, style, style seed, size, "
                                    "renderer version; on a DEM also its fingerprint, the camera's height, the sun"),
    Columns("file_size, file_mtime_ns", I64, "the view's size and modification time just after it was written"),
    Columns("sun_azimuth, sun_elevation", F64, "degrees: the sun that lit it; null for a view drawn without --dem "
                                               "(a table written before views had a sun lacks them)"),
))

TABLES = {"tiles": TILES, "queries": QUERIES, "pairs": PAIRS, "rejects": REJECTS, "flags": FLAGS, "renders": RENDERS}


@functools.cache
def column_kinds() -> dict[str, str]:
    """Every known column name -> "number" or "text", over all tables (tests/test_format.py checks that one name
    has one kind everywhere)."""
    return {name: "text" if pa.types.is_string(c.type) else "number"
            for table in TABLES.values() for name, c in table.fields().items()}


def write_dataset_table(dataset, name: str, columns: dict, geometry=None, crs_wkt: str | None = None,
                        extra_metadata: dict | None = None) -> Path:
    """Write table ``name`` of ``dataset`` atomically, each column cast to its documented type.

    Args:
        dataset: the dataset directory (a path or a Dataset).
        name: one of :data:`TABLES`.
        columns: column name -> values (numpy array, list or pyarrow array), in the table's order.
        geometry: shapely geometries for the table's geometry column, when it has one.
        crs_wkt: the geometry's CRS (None for a local metric frame).
        extra_metadata: key -> text stored in the Parquet file's metadata.

    Returns:
        The table's path.

    Raises:
        ValueError: a column the format does not know, or a required one missing (a bug in the writer,
            not bad input).
    """
    fmt = TABLES[name]
    cast = _cast_columns(fmt, columns)
    path = Path(dataset) / fmt.file
    if fmt.geometry is not None:
        write_table(path, cast, geometry=geometry, geometry_column=fmt.geometry.names, crs_wkt=crs_wkt,
                    extra_metadata=extra_metadata)
    else:
        write_table(path, cast, extra_metadata=extra_metadata)
    return path


def _cast_columns(fmt: "TableFormat", columns: dict, consume: bool = False) -> dict:
    """The columns in the format's order, each cast to its type; a column the format does not know, or a required
    one missing, is a ValueError (a bug in the writer, not bad input). ``consume`` empties ``columns`` as it goes,
    so that each input can be freed once cast (a block of a million queries is 0.4 GB of columns)."""
    fields = fmt.fields()
    unknown = [c for c in columns if c not in fields]
    missing = [c for c in fmt.required() if c not in columns]
    if unknown or missing:
        raise ValueError(f"{fmt.file}: columns {unknown} are not in the format and {missing} are missing "
                         "(tables/format.py)")
    order = {c: i for i, c in enumerate(fields)}
    take = columns.pop if consume else columns.__getitem__
    return {c: _as(take(c), fields[c].type) for c in sorted(columns, key=order.get)}


class DatasetTableStream:
    """Table ``name`` of a dataset written a piece at a time, for tables too big to hold at once: the same file,
    byte for byte, as :func:`write_dataset_table` of all the pieces together (geoparquet.TableStream).

    Args:
        dataset: the dataset directory.
        name: one of :data:`TABLES`.
        geometry: for a table with a geometry column, the EncodedGeometry's types and bounding box over all the
            rows to come (GeoParquet's metadata precedes them); its wkb is not used.
        crs_wkt: the geometry's CRS.

    Use as a context manager (the file is renamed into place when the block ends without an error); each
    :meth:`write` takes the columns as write_dataset_table does, and the geometry's WKB with a geometry column.
    """

    def __init__(self, dataset, name: str, geometry: EncodedGeometry | None = None, crs_wkt: str | None = None):
        self.fmt = TABLES[name]
        self.path = Path(dataset) / self.fmt.file
        self.geometry, self.crs_wkt = geometry, crs_wkt
        self._stream: TableStream | None = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> "DatasetTableStream":
        return self

    def write(self, columns: dict, wkb: pa.Array | None = None) -> None:
        """Add rows: column name -> values (all of one length; the dict is emptied as each is cast), and their
        geometry as WKB."""
        arrays = _cast_columns(self.fmt, columns, consume=True)
        if self.fmt.geometry is not None:
            arrays[self.fmt.geometry.names] = wkb
        table = pa.table(arrays)
        if self._stream is None:
            column = self.fmt.geometry.names if self.fmt.geometry is not None else "geometry"
            schema = table.schema.with_metadata(file_metadata(table.schema, self.geometry, column, self.crs_wkt,
                                                              None))
            self._stream = self._stack.enter_context(TableStream(self.path, schema))
        self._stream.write(table)

    def close(self) -> None:
        """Finish the temporary file (the rename comes when the block ends)."""
        if self._stream is not None:
            self._stream.close()

    def __exit__(self, kind, error, trace) -> bool:
        return self._stack.__exit__(kind, error, trace)


def _as(values, type_: pa.DataType) -> pa.Array:
    if isinstance(values, (pa.Array, pa.ChunkedArray)):
        return values.cast(type_)
    if pa.types.is_string(type_):
        if isinstance(values, np.ndarray) and values.dtype.kind == "U":
            return pa.array(values, type_)
        return pa.array([str(v) for v in values], type_)  # numpy text of objects would stop at a NUL
    return pa.array(np.asarray(values)).cast(type_)


def markdown_table(name: str) -> str:
    """The column table of ``name`` as docs/formats.md holds it."""
    return format_markdown(TABLES[name])


def format_markdown(fmt: TableFormat) -> str:
    """A table format's columns as a markdown table: column, type, meaning."""
    rows = ["| column | type | meaning |", "|---|---|---|"]
    for c in fmt.columns + ((fmt.geometry,) if fmt.geometry else ()):
        kind = "binary (WKB)" if c is fmt.geometry else _type_name(c.type)
        rows.append(f"| {c.names} | {kind} | {c.when + ': ' if c.when else ''}{c.meaning} |")
    if fmt.open is not None:
        rows.append(f"| {fmt.open.names} | {' or '.join(_type_name(t) for t in fmt.open.types)} | {fmt.open.meaning} |")
    return "\n".join(rows)


def _type_name(type_: pa.DataType) -> str:
    if pa.types.is_list(type_):
        return f"list of {_type_name(type_.value_type)}"
    return TYPE_NAMES.get(type_, str(type_))
