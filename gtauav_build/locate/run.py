"""`gtauav locate`: find photos that have no GPS on a map, through a gallery index.

Per photo (docs/locate.md): its size, camera (focal length from XMP/EXIF, else --hfov),
height (DJI's RelativeAltitude, else EXIF GPSAltitude with --ground-elevation, else
--altitude) and attitude (DJI gimbal or Pix4D XMP, else --assume-nadir) from its metadata;
its embedding by the index's model; the top-K tiles of the index (all of them, or those
within --radius of --near, or with --sequence first those near the previous photo's fix);
then localize's matching, at the tile's scale (matching/match.py). The fix is the point under
the camera when the photo gives its attitude (the vertical through the matched homography),
else the camera position the homography implies (decomposed with the intrinsics), else the
view's centre; with the heading the match implies.

Every photo gets a row: located or not, with the reason. DIR/fixes.csv and DIR/fixes.parquet
(GeoParquet points in lon/lat, null where not located) hold them; DIR/summary.json is
written last.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely
from pyarrow import csv
from tqdm import tqdm

from ..cluster.executor import SERIAL
from ..encode.source import ModelSource
from ..errors import DatasetError, InputError, UsageError
from ..geo.camera import Intrinsics, intrinsics_from_fov
from ..geo.crs import dataset_to_lonlat, lonlat_to_dataset, on_earth
from ..geo.footprint import footprints
from ..interop.photos import camera, capture_time, find_photos, photo_attitude, photo_height, read_photo
from ..learn import EMBED_BATCH
from ..log import progress_enabled
from ..matching.estimate import QueryCamera
from ..matching.evidence import Evidence, evidence_columns
from ..matching.match import Matching, MatchOptions
from ..matching.run import Candidate, QueryJob, localize_query
from ..memory import give_back_freed
from ..pairing.iou import polygon_area
from ..tables.atomic import atomic_path, write_text_atomic
from ..tables.geoparquet import write_table
from ..tables.lock import locked, reader_lock
from ..tables.reports import FIXES_CSV, FIXES_PARQUET, FIXES_TABLE, INDEX_JSON, INDEX_TILES, SUMMARY_JSON, check_written
from ..tiles.maps import lonlat_wkt
from .index import GalleryIndex, model_identity, open_index, output_beside, same_model, weights_digest

DEFAULT_RADIUS = 500.0  # metres around the previous fix (--sequence) when --radius is not given


@dataclass
class LocateOptions:
    """`gtauav locate`'s settings: retrieval depth, matching, what to assume where metadata is silent, where to look."""

    top_k: int = 20
    match: MatchOptions = field(default_factory=MatchOptions)
    altitude: float | None = None  # metres above the ground, for photos that record no height
    ground_elevation: float | None = None
    assume_nadir: bool = False
    hfov: float | None = None
    sensor_aspect: float = 4 / 3
    near: tuple[float, float] | None = None  # (lat, lon)
    radius: float | None = None  # metres, around --near or (with sequence) the previous fix
    sequence: bool = False
    batch_size: int = EMBED_BATCH
    precision: str = "auto"  # of the photos' embedding; the index records its own
    device: str | None = None

    def validate(self) -> None:
        """Refuse option values locate cannot use, with the flag named."""
        self.match.validate()
        if self.top_k < 1:
            raise UsageError(f"--top-k {self.top_k}: must be at least 1")
        if self.radius is not None and not self.radius > 0:
            raise UsageError(f"--radius {self.radius}: must be a positive number of metres")
        if self.near is not None and self.radius is None:
            raise UsageError("--near needs --radius M (metres around it to search)")
        if self.radius is not None and self.near is None and not self.sequence:
            raise UsageError(f"--radius {self.radius:g}: metres around --near LAT,LON or, with --sequence, around the "
                             "previous fix; give one of them, or leave --radius out")
        if self.altitude is not None and not self.altitude > 0:
            raise UsageError(f"--altitude {self.altitude}: must be a positive height above the ground (m)")
        if self.near is not None and not on_earth(*self.near):
            raise UsageError(f"--near {self.near[0]},{self.near[1]}: give LAT,LON in degrees")


@dataclass
class Photo:
    """One photo to locate: what its metadata gives, or why it cannot be used."""

    path: Path
    name: str
    when: str = ""
    camera: QueryCamera | None = None
    reason: str | None = None
    height_source: str | None = None
    attitude_source: str | None = None


def collect_photos(inputs: list[Path], recursive: bool = False) -> list[Photo]:
    """The photos named or found in folders, sorted by capture time then name; an InputError when none."""
    paths: list[Path] = []
    for p in map(Path, inputs):
        if p.is_dir():
            paths += find_photos(p, recursive)
        elif p.is_file():
            paths.append(p)
        elif p.exists():  # a FIFO or a device would block or stream without end
            raise InputError(f"{p}: not a regular file (a FIFO, socket or device); give photo files or folders")
        else:
            raise InputError(f"{p}: no such photo or folder")
    if not paths:
        raise InputError("no photos given")
    return [Photo(p, p.name) for p in paths]


def read_camera(photo: Photo, opts: LocateOptions) -> None:
    """Fill ``photo.camera`` from its metadata and the options, or ``photo.reason``."""
    try:
        meta = read_photo(photo.path)
    except InputError as exc:
        photo.reason = str(exc)
        return
    photo.when = capture_time(meta)
    w, h = meta.width, meta.height
    try:
        hfov, vfov, _ = camera(meta, opts.hfov, None, opts.sensor_aspect)
        fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(hfov, vfov, w, h))
    except InputError:
        fx = fy = cx = cy = math.nan  # no focal length: matched over a small scale pyramid, heading only
    alt, reference, _ = photo_height(meta, opts.ground_elevation)
    photo.height_source = reference
    if alt is None and opts.altitude is not None:
        alt, photo.height_source = opts.altitude, "--altitude"
    if alt is not None and not alt > 0:
        photo.reason = f"{photo.path}: height {alt:.1f} m above the ground is not positive; check --ground-elevation"
        return
    angles, photo.attitude_source, _ = photo_attitude(meta, opts.assume_nadir)
    angles = angles or {"roll": math.nan, "pitch": math.nan, "yaw": math.nan}
    area = math.nan
    known = np.isfinite([fx, angles["roll"], angles["pitch"]]).all() and alt is not None
    if known:  # the footprint the pose predicts: a match of another scale is refused (estimate.py)
        fp = footprints([0.0], [0.0], [alt], [angles["roll"]], [angles["pitch"]], [0.0], Intrinsics(fx, fy, cx, cy, w, h),
                        1e5)
        area = float(abs(polygon_area(fp.corners))[0]) if fp.ok[0] else math.nan
    photo.camera = QueryCamera(w, h, fx, fy, cx, cy, angles["roll"], angles["pitch"], angles["yaw"], area,
                               math.nan if alt is None else alt)


class _Gallery:
    """The index's tiles with their ground centres, and which lie near a point."""

    def __init__(self, index: GalleryIndex):
        self.index = index
        t = index.tiles
        self.ids = np.asarray(t.column("tile_id").to_pylist(), dtype=object)
        self.maps = (np.asarray(t.column("map").to_pylist(), dtype=object) if "map" in t.column_names
                     else np.full(t.num_rows, None, dtype=object))
        self.xy = np.stack([t.column("center_x").to_numpy(), t.column("center_y").to_numpy()], -1)
        self.bounds = np.stack([t.column(c).to_numpy() for c in ("minx", "miny", "maxx", "maxy")], -1)
        self.paths = [str(index.dataset.tile_image(p, index.path / INDEX_TILES)) for p in t.column("path").to_pylist()]
        self.crs = {(None if not index.record["multi_map"] else name): m["crs_wkt"]
                    for name, m in index.record["maps"].items()}

    def near_lonlat(self, lat: float, lon: float, radius: float) -> np.ndarray:
        """Rows of the tiles centred within ``radius`` metres of a WGS 84 point (each map in its own CRS)."""
        rows = []
        for name, wkt in self.crs.items():
            if wkt is None:
                raise UsageError("--near needs a georeferenced dataset (this one is in a local metric frame)")
            x, y = lonlat_to_dataset(np.array([lon]), np.array([lat]), wkt, "--near")
            rows.append(self.near_xy(name, x[0], y[0], radius))
        return np.concatenate(rows)

    def near_xy(self, map_name, x: float, y: float, radius: float) -> np.ndarray:
        """Rows of the tiles of ``map_name`` centred within ``radius`` metres of (x, y) in its CRS."""
        sel = (self.maps == map_name) if map_name is not None else np.ones(len(self.ids), bool)
        d = np.hypot(self.xy[:, 0] - x, self.xy[:, 1] - y)
        return np.flatnonzero(sel & (d <= radius))

    def lonlat(self, map_name, x: float, y: float) -> tuple[float | None, float | None]:
        """WGS 84 of a point of a map (None in a local metric frame)."""
        wkt = self.crs.get(map_name)
        if wkt is None:
            return None, None
        lon, lat = dataset_to_lonlat(np.array([x]), np.array([y]), wkt)
        return float(lon[0]), float(lat[0])


def _model(index: GalleryIndex, model, checkpoint: Path | None):
    """The model the index was built with: the one given (checked against the index's record) or rebuilt
    from the record (a checkpoint, or a packaged pretrained backbone)."""
    from ..learn.model import build_model

    rec = index.record["model"]
    if model is None and checkpoint is None:
        if rec.get("checkpoint"):
            checkpoint = Path(rec["checkpoint"])
            if not checkpoint.is_file():
                raise DatasetError(f"{index.path}: its model {checkpoint} is gone; give --checkpoint")
        elif rec.get("init", {}).get("kind") == "packaged":
            try:
                model = build_model(rec["backbone"], rec["img_size"], pretrained=True)
            except UsageError as exc:  # the names come from index.json, not from an option the user gave
                raise DatasetError(f"{index.path / INDEX_JSON}: its model (backbone {rec['backbone']!r}, input "
                                   f"{rec['img_size']} px) cannot be rebuilt here ({str(exc).partition(': ')[2][:160]}); "
                                   "give the index's model with --checkpoint or --backbone, or rebuild the index") from None
        else:
            raise UsageError(f"{index.path}: built with a {rec.get('init', {}).get('kind')} {rec['backbone']}; give the "
                             "same model options as `gtauav index` had (--backbone, --weights or --checkpoint)")
    model, _ = (ModelSource(checkpoint=checkpoint) if checkpoint is not None else ModelSource(model=model)).resolve()
    asked = model_identity(model, checkpoint)
    why = same_model(rec, asked) or (None if rec.get("weights_digest") == weights_digest(model) else
                                     "weights that differ from the index's (another seed or weights file)")
    if why:
        raise UsageError(f"{index.path}: built with another model: this one has {why}; rebuild the index with it "
                         "or give the index's model")
    return model


def _embed(model, photos: list[Photo], opts: LocateOptions) -> np.ndarray:
    from ..encode.embed import embed

    return embed(model, [p.path for p in photos], "drone", SERIAL, opts.batch_size, opts.device, opts.precision)


@dataclass
class Fix:
    """One photo's outcome."""

    photo: Photo
    localized: bool = False
    x: float | None = None
    y: float | None = None
    map: str | None = None
    tile: int = -1
    rank: int = 0
    inliers: int = 0
    heading: float | None = None
    roll: float | None = None
    pitch: float | None = None
    height: float | None = None
    search: str | None = None
    reason: str | None = None
    seconds: float = 0.0
    candidates: list[int] = field(default_factory=list)  # the tile rows tried, in rank order
    image_to_ground: list[float] | None = None  # the chosen match's G (pixel-edge coordinates -> metres)
    evidence: Evidence | None = None  # what backs the match (matching/evidence.py), a refused one's too
    matcher: str | None = None  # the matcher that placed it (a cascade's member)


def _match(photo: Photo, rows: np.ndarray, gallery: _Gallery, matching: Matching):
    """localize's matching of one photo against the tiles ``rows`` (in rank order): (result, camera used)."""
    cam = photo.camera
    # the point below the camera does not depend on its heading: an unknown yaw stays unknown (NaN), and a learned
    # matcher tries four headings for it (matching/match.py DroneView.attempts)
    where = "camera" if np.isfinite([cam.fx, cam.roll, cam.pitch]).all() else "footprint"
    cands = [Candidate(r + 1, gallery.paths[g], tuple(float(v) for v in gallery.bounds[g])) for r, g in enumerate(rows)]
    return localize_query(QueryJob(0, str(photo.path), cam, cands), matching, where)


def _fix_from(photo: Photo, rows: np.ndarray, res, gallery: _Gallery, search: str) -> Fix:
    if not res.localized:
        return Fix(photo, search=search, reason=res.reason, tile=int(rows[0]) if len(rows) else -1, rank=1,
                   candidates=[int(r) for r in rows], evidence=res.evidence)
    g = int(rows[res.chosen])
    att = res.attitude
    x, y = res.xy  # the point under the camera when the photo gives its attitude (metres better, measured)
    if not np.isfinite([photo.camera.roll, photo.camera.pitch]).all() and att is not None and att.position is not None:
        x, y = float(att.position[0]), float(att.position[1])  # else the camera the homography implies
    return Fix(photo, True, x, y, gallery.maps[g], g, res.chosen + 1, res.inliers,
               None if att is None else att.heading, None if att is None else att.roll,
               None if att is None else att.pitch,
               None if att is None or att.position is None else float(att.position[2]), search,
               candidates=[int(r) for r in rows], image_to_ground=res.image_to_ground, evidence=res.evidence,
               matcher=res.matcher)


@locked("out", reads=("index_path",))
def locate(index_path: Path, inputs: list[Path], out: Path, opts: LocateOptions, model=None,
           checkpoint: Path | None = None, overwrite: bool = False, recursive: bool = False) -> dict:
    """`gtauav locate`: find photos without GPS on the index's map.

    Args:
        index_path: a `gtauav index` folder; a reader lock is held on it.
        inputs: photos, or folders of them.
        out: the fixes folder (fixes.parquet, fixes.csv, summary.json).
        opts: the LocateOptions.
        model: an Encoder in memory; or
        checkpoint: the checkpoint, which must be the one the index was built with.
        overwrite: replace fixes in ``out``.
        recursive: look in subfolders of ``inputs``.

    Returns:
        summary.json's content.
    """
    opts.validate()
    out = Path(out)
    ds = output_beside(index_path, out, "fixes")
    if (out / SUMMARY_JSON).exists() and not overwrite:
        raise DatasetError(f"{out / SUMMARY_JSON} exists; pass --overwrite to replace these fixes")
    with reader_lock(ds.path):  # its tiles are matched until the end: no `tile --overwrite` meanwhile
        return _locate(index_path, inputs, out, opts, model, checkpoint, recursive)


def _locate(index_path: Path, inputs: list[Path], out: Path, opts: LocateOptions, model, checkpoint,
            recursive: bool) -> dict:
    t0 = time.perf_counter()
    index = open_index(index_path)
    gallery = _Gallery(index)
    photos = collect_photos(inputs, recursive)
    for p in photos:
        read_camera(p, opts)
    photos.sort(key=lambda p: (p.when, p.name))
    usable = [p for p in photos if p.reason is None]
    fixes: dict[int, Fix] = {id(p): Fix(p, reason=p.reason) for p in photos if p.reason is not None}
    if usable:
        model = _model(index, model, checkpoint)
        emb = _embed(model, usable, opts)
        give_back_freed()  # the embedding's activations: matching starts from the model's own memory
        t_embed = time.perf_counter() - t0
        matching = Matching(opts.match)
        subset = None if opts.near is None else gallery.near_lonlat(*opts.near, opts.radius)
        if subset is not None and not len(subset):
            raise UsageError(f"--near {opts.near[0]},{opts.near[1]} --radius {opts.radius:g}: no tile of the index lies there")
        _, ranked = index.search(emb, opts.top_k, subset)  # every photo at once: a batch costs about one search
        previous: Fix | None = None
        bar = tqdm(usable, desc="locating", unit="photo", disable=not progress_enabled(), leave=False)
        for i, photo in enumerate(bar):
            t1 = time.perf_counter()
            fix = None
            if opts.sequence and previous is not None and previous.localized:
                near = gallery.near_xy(previous.map, previous.x, previous.y, opts.radius or DEFAULT_RADIUS)
                if len(near):
                    rows = index.search(emb[i:i + 1], opts.top_k, near)[1][0]
                    fix = _fix_from(photo, rows, _match(photo, rows, gallery, matching), gallery, "near the previous fix")
                    fix = fix if fix.localized else None
            if fix is None:
                rows = ranked[i]
                fix = _fix_from(photo, rows, _match(photo, rows, gallery, matching), gallery,
                                "near --near" if subset is not None else "whole gallery")
            fix.seconds = time.perf_counter() - t1
            fixes[id(photo)] = previous = fix
    else:
        t_embed = time.perf_counter() - t0
    ordered = [fixes[id(p)] for p in photos]
    summary = _summary(index, ordered, opts, t_embed, time.perf_counter() - t0)
    out.mkdir(parents=True, exist_ok=True)
    (out / SUMMARY_JSON).unlink(missing_ok=True)
    _write_fixes(out, ordered, gallery)
    write_text_atomic(out / SUMMARY_JSON, json.dumps(summary, indent=2) + "\n")
    return summary


def _summary(index: GalleryIndex, fixes: list[Fix], opts: LocateOptions, t_embed: float, total: float) -> dict:
    located = [f for f in fixes if f.localized]
    return {
        "index": str(index.path), "dataset": index.record["dataset"], "model": index.record["model"],
        "search": index.record["search"], "settings": {**{k: v for k, v in asdict(opts).items() if k != "match"},
                                                       **asdict(opts.match)},
        "photos": len(fixes), "located": len(located),
        "median_inliers": float(np.median([f.inliers for f in located])) if located else None,
        "by_confidence": {c: sum(f.evidence.confidence == c for f in located if f.evidence) for c in ("confirmed", "distinct")},
        "refused_as_ambiguous": sum(not f.localized and f.evidence is not None for f in fixes),
        "seconds": {"total": total, "metadata_and_embedding": t_embed,
                    "per_photo": total / max(1, len(fixes)),
                    "matching_median": float(np.median([f.seconds for f in fixes if f.photo.reason is None]))
                    if any(f.photo.reason is None for f in fixes) else None},
        "not_located": {f.photo.name: f.reason for f in fixes if not f.localized},
    }


def _write_fixes(out: Path, fixes: list[Fix], gallery: _Gallery) -> None:
    """fixes.csv and fixes.parquet (GeoParquet points in lon/lat; null where not located)."""
    lonlat = [gallery.lonlat(f.map, f.x, f.y) if f.localized else (None, None) for f in fixes]
    cols = {
        "image": [str(f.photo.path) for f in fixes],
        "localized": [f.localized for f in fixes],
        "lat": [ll[1] for ll in lonlat], "lon": [ll[0] for ll in lonlat],
        "x": [f.x for f in fixes], "y": [f.y for f in fixes],
        "map": [None if f.map is None else str(f.map) for f in fixes],
        "heading_deg": [f.heading for f in fixes], "roll_deg": [f.roll for f in fixes],
        "pitch_deg": [f.pitch for f in fixes], "height_m": [f.height for f in fixes],
        "inliers": [f.inliers for f in fixes],
        "matcher": [f.matcher for f in fixes],
        "tile_id": [str(gallery.ids[f.tile]) if f.tile >= 0 else None for f in fixes],
        "tile_rank": [f.rank for f in fixes],
        "search": [f.search for f in fixes],
        "height_source": [f.photo.height_source for f in fixes],
        "attitude_source": [f.photo.attitude_source for f in fixes],
        "reason": [f.reason for f in fixes],
        "seconds": [f.seconds for f in fixes],
        **evidence_columns([f.evidence for f in fixes], [f.localized for f in fixes]),
        "candidates": [[str(gallery.ids[r]) for r in f.candidates] for f in fixes],
        "image_to_ground": [f.image_to_ground for f in fixes],
    }
    types = FIXES_TABLE.fields()  # the declared types: a column of nothing but nulls keeps its type
    table = {k: pa.array(v, type=types[k].type) for k, v in cols.items()}
    flat = {k: v for k, v in table.items() if k not in ("candidates", "image_to_ground")}  # CSV has no lists
    with atomic_path(out / FIXES_CSV) as tmp:
        csv.write_csv(pa.table(flat), tmp)
    if any(wkt is not None for wkt in gallery.crs.values()):
        points = np.array([shapely.Point(ll) if ll[0] is not None else None for ll in lonlat], dtype=object)
        write_table(out / FIXES_PARQUET, table, geometry=points, geometry_column="position", crs_wkt=lonlat_wkt())
    else:  # a local metric frame: the points in its metres, no CRS
        points = np.array([shapely.Point(f.x, f.y) if f.localized else None for f in fixes], dtype=object)
        write_table(out / FIXES_PARQUET, table, geometry=points, geometry_column="position", crs_wkt=None)
    check_written(out / FIXES_PARQUET)

