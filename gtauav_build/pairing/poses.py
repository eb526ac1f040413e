"""Reading and checking drone poses (CSV, Parquet or JSON Lines).

Columns (docs/poses.md): image; x, y (dataset CRS) or lat, lon (WGS84); map
(the map's name, in multi-map datasets only); alt
(height above ground, m); roll, pitch, yaw (degrees, docs/conventions.md);
the camera as hfov, vfov or fx, fy, cx, cy, plus width, height. Camera columns
may be absent when CLI defaults are given; a NaN cell takes the default too.

A missing column is fatal (it concerns every row). A bad value refuses that
row only, with a reason that names the row, the column and the value.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from pyarrow import csv
from pyarrow import json as pajson

from ..dataset import unsafe_name
from ..errors import InputError
from ..geo.camera import resolve_intrinsics
from ..geo.terrain import ALT_REFS, camera_heights, takeoff_heights
from ..tables.images import require_regular

ANGLE_RANGES = {"roll": (-90.0, 90.0), "pitch": (-180.0, 90.0), "yaw": (-360.0, 360.0)}


@dataclass
class CameraDefaults:
    """Camera values for poses that leave them out (the pair and render flags --hfov, --vfov, --width, --height)."""
    hfov: float | None = None
    vfov: float | None = None
    width: int | None = None
    height: int | None = None


@dataclass
class Poses:
    """Per-row arrays of length N (all rows of the file, refused ones included)."""

    source: Path
    image: np.ndarray
    x: np.ndarray
    y: np.ndarray
    alt: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    yaw: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    hfov: np.ndarray
    vfov: np.ndarray
    width: np.ndarray
    height: np.ndarray
    lat: np.ndarray | None
    lon: np.ndarray | None
    reason: np.ndarray  # None where the row is usable so far
    map: np.ndarray | None = None  # map name per row, for multi-map datasets
    digest: np.ndarray | None = None  # :meth:`digests` of the rows as read, once a reader asks for them
    group: np.ndarray | None = None  # each row's map, by its number in the dataset (pairing sets it)
    alt_ref: np.ndarray | None = None  # agl / asl / takeoff per row ("" where the file leaves it to --alt-ref)
    takeoff: dict | None = None  # takeoff_elevation / _x / _y / _lat / _lon columns the file gives
    first_row: int = 0  # the file's row index of this block's first row (pairing reads big files in blocks)

    def alt_refs(self, default: str) -> np.ndarray:
        """Each row's altitude reference: its alt_ref, else ``default``."""
        if self.alt_ref is None:
            return np.full(len(self), default, dtype=object)
        return np.where(self.alt_ref == "", default, self.alt_ref).astype(object)

    def refuse_datums_without_dem(self, default: str) -> None:
        """Refuse the rows whose altitude reference (their alt_ref, else ``default``) is asl or takeoff: on flat
        ground nothing says how high the ground under them is."""
        refs = self.alt_refs(default)
        self.refuse(refs != "agl", lambda i: f"alt_ref {refs[i]} needs --dem: a height above a datum or the "
                    "take-off point says nothing of the ground's height under the camera")

    def camera_heights(self, rows: np.ndarray, terrain, crs_wkt: str | None, default: str) -> tuple:
        """The camera heights of ``rows`` in the terrain's datum, from their altitude references and take-off
        points (geo/terrain.py).

        Args:
            rows: the rows (positions already in the terrain's CRS).
            terrain: the ground.
            crs_wkt: its CRS (for takeoff_lat, takeoff_lon).
            default: the altitude reference of rows without an alt_ref.

        Returns:
            (z, why) for ``rows``: heights, and None or why a row's height cannot be known.
        """
        takeoff_z = takeoff_heights(self.takeoff, rows, terrain, crs_wkt, str(self.source))
        return camera_heights(self.x[rows], self.y[rows], self.alt[rows], self.alt_refs(default)[rows], terrain,
                              takeoff_z)

    def __len__(self) -> int:
        return len(self.image)

    def refuse(self, mask: np.ndarray, reason) -> None:
        """Record a reason on rows not refused yet; ``reason`` is a string or a function of the row."""
        for i in np.flatnonzero(mask & (self.reason == None)):  # noqa: E711 (object array)
            self.reason[i] = reason(i) if callable(reason) else reason

    @property
    def ok(self) -> np.ndarray:
        """Rows not refused."""
        return self.reason == None  # noqa: E711

    def digests(self) -> np.ndarray:
        """Per row, a 16-hex digest of the pose as read (position, attitude, and the camera's intrinsics as
        fractions of the image, which a render at another --size keeps): render records it with each view,
        pair and validate compare it, so a view drawn from another pose is told apart."""
        with np.errstate(invalid="ignore", divide="ignore"):
            fx, fy, cx, cy = resolve_intrinsics(self.fx, self.fy, self.cx, self.cy, self.hfov, self.vfov,
                                                self.width, self.height)
            w, h = np.asarray(self.width, float), np.asarray(self.height, float)
            nan = np.full(len(self), np.nan)
            cols = [self.x, self.y, nan if self.lat is None else self.lat, nan if self.lon is None else self.lon,
                    self.alt, self.roll, self.pitch, self.yaw, fx / w, fy / h, cx / w, cy / h]
            values = np.round(np.column_stack([np.asarray(c, np.float64) for c in cols]), 9)
        values = np.where(np.isfinite(values), values, 0.0) + 0.0  # NaN as 0, -0 as 0: one digest per pose
        return np.array([hashlib.blake2b(row.tobytes(), digest_size=8).hexdigest() for row in values])


def read_pose_table(path: Path) -> pa.Table:
    """A pose file (CSV, Parquet or JSON Lines) as a pyarrow Table; an unreadable file is an InputError."""
    path, suffix = _pose_file(path)
    try:
        if suffix == ".csv":
            return csv.read_csv(path, convert_options=csv.ConvertOptions(column_types=TEXT_COLUMNS))
        if suffix in (".parquet", ".pq"):
            return pq.read_table(path)
        return pajson.read_json(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{path}: cannot parse as {suffix.lstrip('.')} ({exc})") from exc


TEXT_COLUMNS = {"image": pa.string(), "map": pa.string()}  # names stay text: a map called "01" is not the number 1
STREAM_BYTES = 1 << 20  # bytes of a text pose file parsed at a time when streamed (Arrow's default block)
NUMBER_COLUMNS = ("x", "y", "lat", "lon", "alt", "roll", "pitch", "yaw", "fx", "fy", "cx", "cy", "hfov", "vfov", "width",
                  "height", "takeoff_elevation", "takeoff_x", "takeoff_y", "takeoff_lat", "takeoff_lon")


def _pose_file(path: Path) -> tuple[Path, str]:
    """The pose file and its suffix, once it is known to be a regular file of a known format."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: poses file not found")
    require_regular(path, "poses")  # a FIFO would block the reader forever
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".parquet", ".pq", ".jsonl", ".ndjson", ".json"):
        raise InputError(f"{path}: unknown poses format {suffix!r}; use .csv, .parquet or .jsonl")
    return path, suffix


def read_pose_blocks(path: Path, rows: int) -> Iterator[pa.Table]:
    """The pose file as tables of ``rows`` rows each (the last one shorter; one empty table when the file has no
    rows), streamed: only a block or two is in memory at a time.

    Args:
        path: the pose file (CSV, Parquet or JSON Lines).
        rows: the rows of a block.

    Yields:
        pyarrow Tables whose columns hold the values :func:`read_pose_table` gives. A streamed text file fixes its
        column types on its first block; where a later value does not fit them (a typo, a JSON integer column
        turning fractional), the file is read whole from there on, as read_pose_table reads it.
    """
    path, suffix = _pose_file(path)
    done = 0
    try:
        for block in _regrouped(_batches(path, suffix), rows):
            done += block.num_rows
            yield block
        return
    except (pa.ArrowInvalid, OSError):
        pass  # types fixed on the first block do not hold further on
    whole = read_pose_table(path)
    for start in range(done, whole.num_rows, rows):
        yield whole.slice(start, rows)


def _batches(path: Path, suffix: str) -> tuple[pa.Schema, Iterator[pa.RecordBatch]]:
    """The file's schema and its record batches, read as they come."""
    if suffix in (".parquet", ".pq"):
        file = pq.ParquetFile(path, pre_buffer=False)  # pre-buffered, a row group's read-ahead held 0.5 GB more
        return file.schema_arrow, file.iter_batches()
    if suffix == ".csv":  # numbers as float64 (what pairing casts them to), so that later blocks fit the first's types
        types = TEXT_COLUMNS | {c: pa.float64() for c in NUMBER_COLUMNS}
        reader = csv.open_csv(path, read_options=csv.ReadOptions(block_size=STREAM_BYTES),
                              convert_options=csv.ConvertOptions(column_types=types))
    else:
        reader = pajson.open_json(path, read_options=pajson.ReadOptions(block_size=STREAM_BYTES))
    return reader.schema, iter(reader)


def _regrouped(source: tuple[pa.Schema, Iterator[pa.RecordBatch]], rows: int) -> Iterator[pa.Table]:
    """Record batches regrouped into tables of ``rows`` rows (at least one table, empty for an empty file)."""
    schema, batches = source
    pending, have, yielded = [], 0, False
    for batch in batches:
        pending.append(batch)
        have += batch.num_rows
        while have >= rows:
            table = pa.Table.from_batches(pending, schema)
            yield table.slice(0, rows)
            yielded = True
            pending, have = table.slice(rows).to_batches(), have - rows
    if have or not yielded:
        yield pa.Table.from_batches(pending, schema)


def _float_column(table: pa.Table, name: str, path: Path, first_row: int = 0) -> np.ndarray:
    col = table.column(name)
    try:
        return np.asarray(col.cast(pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        # report the first value that is not a number
        for i, v in enumerate(col.to_pylist()):
            try:
                float(v) if v is not None else None
            except (TypeError, ValueError):
                raise InputError(f"{path}: row {first_row + i + 1}, column {name!r}: {v!r} is not a number") from None
        raise


TAKEOFF_COLUMNS = ("elevation", "x", "y", "lat", "lon")  # takeoff_*: where alt_ref takeoff is measured from


def load_poses(path: Path, defaults: CameraDefaults | None = None) -> Poses:
    """Read the file, check the columns, and return per-row arrays (rows not yet judged)."""
    path = Path(path)
    return poses_from_table(read_pose_table(path), path, defaults)


def poses_from_table(table: pa.Table, path: Path, defaults: CameraDefaults | None = None, first_row: int = 0,
                     duplicates: "Duplicates | None" = None) -> Poses:
    """The rows of ``table`` (the whole pose file, or a block of it) as checked per-row arrays.

    Args:
        table: the rows, as read from ``path``.
        path: the pose file, for messages.
        defaults: the camera values of rows that leave them out.
        first_row: the file's row index of the table's first row (messages and rejects name file rows).
        duplicates: the file's repeated query ids (:func:`find_duplicates` of all its rows); None finds them in
            ``table`` alone (the whole file).

    Returns:
        The Poses, refused rows carrying their reasons.
    """
    n = table.num_rows
    check_required(table, path)
    x, y, lat, lon = _position_columns(table, path, first_row)
    camera, use_intrinsics = _camera_columns(table, path, defaults or CameraDefaults(), first_row)
    floats = {c: _float_column(table, c, path, first_row) for c in ("alt", "roll", "pitch", "yaw")}
    poses = Poses(
        source=path,
        image=image_names(table),
        x=x if x is not None else np.full(n, np.nan),
        y=y if y is not None else np.full(n, np.nan),
        **floats,
        **camera,
        lat=lat, lon=lon,
        reason=np.full(n, None, dtype=object),
        map=_text(table, "map") if "map" in table.column_names else None,
        alt_ref=(np.char.lower(_text(table, "alt_ref").astype(str)).astype(object)
                 if "alt_ref" in table.column_names else None),
        takeoff={c: _float_column(table, f"takeoff_{c}", path, first_row) for c in TAKEOFF_COLUMNS
                 if f"takeoff_{c}" in table.column_names} or None,
        first_row=first_row,
    )
    check_rows(poses, use_intrinsics, duplicates if duplicates is not None else find_duplicates(poses.image))
    return poses


def _text(table: pa.Table, name: str) -> np.ndarray:
    """A column as text, "" where empty."""
    return np.asarray(["" if v is None else str(v) for v in table.column(name).to_pylist()], dtype=object)


def image_names(table: pa.Table) -> np.ndarray:
    """The image column as text ("" where empty)."""
    return _text(table, "image")


@dataclass
class Duplicates:
    """Rows whose query id (the image name without its extension) an earlier row already has, in row order:
    the row, the earlier row, and that row's image name. Rows are the file's, from 0."""

    rows: np.ndarray
    first: np.ndarray
    first_image: np.ndarray

    def within(self, start: int, stop: int) -> dict[int, tuple[int, str]]:
        """The duplicates among rows start..stop-1: local row -> (the earlier row, its image)."""
        lo, hi = np.searchsorted(self.rows, [start, stop])
        return {int(r) - start: (int(f), str(im)) for r, f, im in
                zip(self.rows[lo:hi], self.first[lo:hi], self.first_image[lo:hi])}


def query_ids(names) -> list[str]:
    """Each image name's query id: ``Path(name).stem``, computed directly for a plain file name (no folder, not
    '.'), which is pathlib's rule for one component, and by pathlib for the rest."""
    out = []
    for name in names:
        if "/" in name or name == ".":
            out.append(Path(name).stem)
        else:
            i = name.rfind(".")
            out.append(name[:i] if 0 < i < len(name) - 1 else name)
    return out


def find_duplicates(blocks, again=None) -> Duplicates:
    """The rows that repeat an earlier row's query id, over the whole file given a block at a time.

    Each query id is kept as its 64-bit hash only (ten million names as strings held 1.7 GB at their peak); the
    rows whose hash another row shares are then read again and compared by their text, in row order, so a hash
    collision never makes a duplicate.

    Args:
        blocks: the file's image names (:func:`image_names`), one array per block, in row order; a single array is
            one block.
        again: a function giving the same blocks anew, for the second look (not needed for a single array).

    Returns:
        The Duplicates; an empty name is never one (it is refused for being empty).
    """
    if isinstance(blocks, np.ndarray):
        blocks, again = [blocks], (lambda names=blocks: [names])
    hashes = [np.fromiter((hash(q) for q in query_ids(names)), np.int64, len(names)) for names in blocks]
    hashes = np.concatenate(hashes) if hashes else np.zeros(0, np.int64)
    order = np.argsort(hashes)
    hashes = hashes[order]
    same = hashes[1:] == hashes[:-1]  # neighbours in hash order that share one
    del hashes
    shared = np.sort(order[np.r_[same, False] | np.r_[False, same]]) if len(order) > 1 else order[:0]
    del order, same
    if not len(shared):
        return Duplicates(shared, shared, np.zeros(0, dtype=object))
    names, start = {}, 0
    for block in again():
        for r in shared[np.searchsorted(shared, start):np.searchsorted(shared, start + len(block))]:
            names[int(r)] = str(block[r - start])
        start += len(block)
    first: dict[str, int] = {}
    rows, firsts = [], []
    for r, name in names.items():  # in row order, as check_rows always read them
        stem = query_ids([name])[0]
        if name and stem in first:
            rows.append(r)
            firsts.append(first[stem])
        else:
            first.setdefault(stem, r)
    return Duplicates(np.array(rows, np.int64), np.array(firsts, np.int64),
                      np.array([names[f] for f in firsts], dtype=object))


def check_required(table: pa.Table, path: Path) -> None:
    """The columns every pose file needs (a missing one concerns every row: an InputError naming them)."""
    _need(table, path, ["image", "alt", "roll", "pitch", "yaw"])


def _need(table, path: Path, cols: list[str], hint: str = "") -> None:
    missing = [c for c in cols if c not in table.column_names]
    if missing:
        raise InputError(
            f"{path}: missing column(s) {', '.join(missing)}{hint}; the file has {', '.join(table.column_names)}"
        )


def _position_columns(table, path: Path, first_row: int) -> tuple:
    """(x, y, lat, lon): metres in the map's CRS, or WGS84 degrees; the pair not given is None."""
    names = set(table.column_names)
    if {"x", "y"} <= names:
        return _float_column(table, "x", path, first_row), _float_column(table, "y", path, first_row), None, None
    if {"lat", "lon"} <= names:
        return None, None, _float_column(table, "lat", path, first_row), _float_column(table, "lon", path, first_row)
    _need(table, path, ["x", "y"], " (or lat, lon)")
    raise AssertionError("unreachable")


def _camera_columns(table, path: Path, defaults: CameraDefaults, first_row: int) -> tuple[dict, bool]:
    """fx, fy, cx, cy, hfov, vfov, width, height per row (columns, else the --hfov ... defaults), and whether
    the file gives intrinsics (then the fields of view are NaN, else the intrinsics are)."""
    names, n = set(table.column_names), table.num_rows

    def camera(name, default):
        values = _float_column(table, name, path, first_row) if name in names else np.full(n, np.nan)
        if default is not None:
            values = np.where(np.isnan(values), float(default), values)
        return values

    use_intrinsics = {"fx", "fy", "cx", "cy"} <= names
    nan = np.full(n, np.nan)
    if use_intrinsics:
        out = {c: camera(c, None) for c in ("fx", "fy", "cx", "cy")} | {"hfov": nan, "vfov": nan}
    else:
        for c, d in (("hfov", defaults.hfov), ("vfov", defaults.vfov)):
            if c not in names and d is None:
                raise InputError(
                    f"{path}: missing column {c} (or fx, fy, cx, cy); add it or give --{c} for every row"
                )
        out = {"fx": nan, "fy": nan, "cx": nan, "cy": nan,
               "hfov": camera("hfov", defaults.hfov), "vfov": camera("vfov", defaults.vfov)}
    for c, d in (("width", defaults.width), ("height", defaults.height)):
        if c not in names and d is None:
            raise InputError(f"{path}: missing column {c}; add it or give --{c} (image size in pixels)")
    out["width"], out["height"] = camera("width", defaults.width), camera("height", defaults.height)
    return out, use_intrinsics


def _fmt(v) -> str:
    return "NaN" if isinstance(v, float) and np.isnan(v) else f"{v:g}"


MAX_IMAGE_SIDE = 100_000  # pixels; larger sides are typos (and would not fit in memory when rendered)


def check_rows(p: Poses, use_intrinsics: bool, duplicates: Duplicates) -> None:
    """Refuse rows with unusable values (position checks come later, in the dataset CRS).

    Args:
        p: the rows (a block of the file, or all of it).
        use_intrinsics: the file gives fx, fy, cx, cy (else fields of view).
        duplicates: the file's repeated query ids (:func:`find_duplicates`).
    """
    p.refuse(p.image == "", "image name is empty")
    why = {i: w for i, n in enumerate(p.image) if n and (w := unsafe_name(n, "drone/images/"))}
    p.refuse(np.isin(np.arange(len(p)), list(why)), lambda i: f"image name {p.image[i]!r} {why[i]}")
    dup = duplicates.within(p.first_row, p.first_row + len(p))
    mask = np.zeros(len(p), bool)
    mask[list(dup)] = True
    p.refuse(mask, lambda i: (f"duplicate image name {p.image[i]!r} (first at row {dup[i][0] + 1})"
                              if p.image[i] == dup[i][1] else
                              f"image {p.image[i]!r} has the query id {Path(p.image[i]).stem!r} of row "
                              f"{dup[i][0] + 1}'s {dup[i][1]!r} (a query id is the name without its extension); "
                              "rename one"))
    pos = (p.lat, p.lon) if p.lat is not None else (p.x, p.y)
    labels = ("lat", "lon") if p.lat is not None else ("x", "y")
    for arr, label in zip(pos, labels):
        p.refuse(~np.isfinite(arr), lambda i, a=arr, c=label: f"{c} is {_fmt(a[i])}")
    if p.lat is not None:
        p.refuse(np.abs(p.lat) > 90, lambda i: f"lat {p.lat[i]:g} is outside [-90, 90]")
        p.refuse(np.abs(p.lon) > 180, lambda i: f"lon {p.lon[i]:g} is outside [-180, 180]")
    p.refuse(~(p.alt > 0), lambda i: f"alt {_fmt(p.alt[i])} is not a positive height above ground (m)")
    if p.alt_ref is not None:
        p.refuse(~np.isin(p.alt_ref, ("",) + ALT_REFS),
                 lambda i: f"alt_ref {p.alt_ref[i]!r} is not one of {', '.join(ALT_REFS)}")
    for name, (lo, hi) in ANGLE_RANGES.items():
        arr = getattr(p, name)
        p.refuse(~((arr >= lo) & (arr <= hi)),
                 lambda i, a=arr, c=name, lo=lo, hi=hi: f"{c} {_fmt(a[i])} is outside [{lo:g}, {hi:g}] degrees")
    if use_intrinsics:
        for name in ("fx", "fy"):
            arr = getattr(p, name)
            p.refuse(~(arr > 0), lambda i, a=arr, c=name: f"{c} {_fmt(a[i])} is not a positive focal length (px)")
        for name in ("cx", "cy"):
            arr = getattr(p, name)
            p.refuse(~np.isfinite(arr), lambda i, a=arr, c=name: f"{c} is {_fmt(a[i])}")
    else:
        for name in ("hfov", "vfov"):
            arr = getattr(p, name)
            p.refuse(~((arr > 0) & (arr < 180)), lambda i, a=arr, c=name: f"{c} {_fmt(a[i])} is outside (0, 180) degrees")
    for name in ("width", "height"):
        arr = getattr(p, name)
        good = (arr >= 1) & (np.mod(arr, 1) == 0)
        p.refuse(~good, lambda i, a=arr, c=name: f"{c} {_fmt(a[i])} is not a positive whole number of pixels")
        p.refuse(arr > MAX_IMAGE_SIDE, lambda i, a=arr, c=name: f"{c} {_fmt(a[i])} exceeds {MAX_IMAGE_SIDE:,} pixels")
