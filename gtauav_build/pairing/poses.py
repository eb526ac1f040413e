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
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: poses file not found")
    require_regular(path, "poses")  # a FIFO would block the reader forever
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            # names stay text: a map called "01" must not become the number 1
            text = csv.ConvertOptions(column_types={"image": pa.string(), "map": pa.string()})
            return csv.read_csv(path, convert_options=text)
        if suffix in (".parquet", ".pq"):
            return pq.read_table(path)
        if suffix in (".jsonl", ".ndjson", ".json"):
            return pajson.read_json(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{path}: cannot parse as {suffix.lstrip('.')} ({exc})") from exc
    raise InputError(f"{path}: unknown poses format {suffix!r}; use .csv, .parquet or .jsonl")


def _float_column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    col = table.column(name)
    try:
        return np.asarray(col.cast(pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        # report the first value that is not a number
        for i, v in enumerate(col.to_pylist()):
            try:
                float(v) if v is not None else None
            except (TypeError, ValueError):
                raise InputError(f"{path}: row {i + 1}, column {name!r}: {v!r} is not a number") from None
        raise


TAKEOFF_COLUMNS = ("elevation", "x", "y", "lat", "lon")  # takeoff_*: where alt_ref takeoff is measured from


def load_poses(path: Path, defaults: CameraDefaults | None = None) -> Poses:
    """Read the file, check the columns, and return per-row arrays (rows not yet judged)."""
    path = Path(path)
    table = read_pose_table(path)
    n = table.num_rows
    _need(table, path, ["image", "alt", "roll", "pitch", "yaw"])
    x, y, lat, lon = _position_columns(table, path)
    camera, use_intrinsics = _camera_columns(table, path, defaults or CameraDefaults())

    def text(name):
        return np.asarray(["" if v is None else str(v) for v in table.column(name).to_pylist()], dtype=object)

    poses = Poses(
        source=path,
        image=text("image"),
        x=x if x is not None else np.full(n, np.nan),
        y=y if y is not None else np.full(n, np.nan),
        **{c: _float_column(table, c, path) for c in ("alt", "roll", "pitch", "yaw")},
        **camera,
        lat=lat, lon=lon,
        reason=np.full(n, None, dtype=object),
        map=text("map") if "map" in table.column_names else None,
        alt_ref=np.char.lower(text("alt_ref").astype(str)).astype(object) if "alt_ref" in table.column_names else None,
        takeoff={c: _float_column(table, f"takeoff_{c}", path) for c in TAKEOFF_COLUMNS
                 if f"takeoff_{c}" in table.column_names} or None,
    )
    check_rows(poses, use_intrinsics)
    return poses


def _need(table, path: Path, cols: list[str], hint: str = "") -> None:
    missing = [c for c in cols if c not in table.column_names]
    if missing:
        raise InputError(
            f"{path}: missing column(s) {', '.join(missing)}{hint}; the file has {', '.join(table.column_names)}"
        )


def _position_columns(table, path: Path) -> tuple:
    """(x, y, lat, lon): metres in the map's CRS, or WGS84 degrees; the pair not given is None."""
    names = set(table.column_names)
    if {"x", "y"} <= names:
        return _float_column(table, "x", path), _float_column(table, "y", path), None, None
    if {"lat", "lon"} <= names:
        return None, None, _float_column(table, "lat", path), _float_column(table, "lon", path)
    _need(table, path, ["x", "y"], " (or lat, lon)")
    raise AssertionError("unreachable")


def _camera_columns(table, path: Path, defaults: CameraDefaults) -> tuple[dict, bool]:
    """fx, fy, cx, cy, hfov, vfov, width, height per row (columns, else the --hfov ... defaults), and whether
    the file gives intrinsics (then the fields of view are NaN, else the intrinsics are)."""
    names, n = set(table.column_names), table.num_rows

    def camera(name, default):
        values = _float_column(table, name, path) if name in names else np.full(n, np.nan)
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


def check_rows(p: Poses, use_intrinsics: bool) -> None:
    """Refuse rows with unusable values (position checks come later, in the dataset CRS)."""
    p.refuse(p.image == "", "image name is empty")
    why = {i: w for i, n in enumerate(p.image) if n and (w := unsafe_name(n, "drone/images/"))}
    p.refuse(np.isin(np.arange(len(p)), list(why)), lambda i: f"image name {p.image[i]!r} {why[i]}")
    first: dict[str, int] = {}
    dup: dict[int, int] = {}
    for i, name in enumerate(p.image):
        stem = Path(name).stem  # the query id
        if name and stem in first:
            dup[i] = first[stem]
        else:
            first.setdefault(stem, i)
    mask = np.zeros(len(p), bool)
    mask[list(dup)] = True
    p.refuse(mask, lambda i: (f"duplicate image name {p.image[i]!r} (first at row {dup[i] + 1})"
                              if p.image[i] == p.image[dup[i]] else
                              f"image {p.image[i]!r} has the query id {Path(p.image[i]).stem!r} of row {dup[i] + 1}'s "
                              f"{p.image[dup[i]]!r} (a query id is the name without its extension); rename one"))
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
