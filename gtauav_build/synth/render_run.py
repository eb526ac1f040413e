"""`gtauav render`: drone views for the poses of a file, written into DATASET/drone/images/.

Each view's record in drone/renders.parquet (tables/renders.py) says which pose
and settings drew it: a rerun keeps the views whose pose, settings and file are
unchanged and draws the rest again. A file in drone/images/ without a record
(a photo copied in, or a view of an older gtauav) is kept and counted: only
--overwrite draws over it.
"""

from __future__ import annotations

import hashlib
import json
import time
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
from pyarrow import csv
from tqdm import tqdm

from ..cluster.cache import forget, shared
from ..cluster.pools import open_executor
from ..dataset import Dataset
from ..errors import DatasetError, InputError, UsageError
from ..geo.camera import resolve_intrinsics
from ..geo.crs import lonlat_to_dataset
from ..geo.terrain import open_dem
from ..log import get_logger, progress_enabled
from ..pairing.poses import CameraDefaults, load_poses
from ..tables.atomic import atomic_path, remove_stale_temporaries
from ..tables.geoparquet import read_table
from ..tables.lock import locked
from ..tables.manifest import file_fingerprint, mark_stale, read_manifest
from ..tables.renders import Journal, drawn_as, read_records, view_mismatch, write_records
from ..tiles.source import open_mosaic
from .render import RENDER_VERSION, Texture, render_view
from .style import STYLES, apply_style
from .sunlight import Sun, parse_sun, view_sun

log = get_logger("render")
VIEWS_PER_CHUNK = 16  # views per task: a task's overhead on a cluster is a few milliseconds, a view about 20


@dataclass
class RenderOptions:
    """`gtauav render`'s settings.

    size: (width, height) of every view, overriding the file's. style: the domain gap (synth/style.py STYLES).
    seed: the style's seed (each view's own depends on its row). workers: threads drawing views (default: one
    per core, at most 8). camera: defaults for the camera columns the file lacks. dem: the ground (a DEM): each
    pixel's ray meets it instead of flat ground (geo/terrain.py), and the poses' altitudes are measured from it.
    dsm: the surface (terrain, roofs, trees): each pixel's ray meets it rather than ``dem``, which still measures
    the altitudes (without ``dem``, the DSM does). alt_ref: the altitude reference of rows without an alt_ref
    column (asl and takeoff need a DEM or DSM). sun: with a DEM or DSM, light each view (synth/sunlight.py):
    "AZ,EL" in degrees, "random" (seeded by ``seed`` and the row; the default with a DEM) or "none".
    """

    size: tuple[int, int] | None = None
    style: str = "none"
    seed: int = 0
    workers: int | None = None
    camera: CameraDefaults | None = None
    dem: Path | None = None
    dsm: Path | None = None
    alt_ref: str = "agl"
    sun: str | None = None


@locked("dataset")
def render_poses(dataset: Path, mosaic_path: Path, poses_path: Path, options: RenderOptions | None = None,
                 overwrite: bool = False, executor=None) -> RenderSummary:
    """`gtauav render`: draw every usable pose's view into DATASET/drone/images.

    Views already drawn from the same pose and settings are kept (drone/renders.parquet); files gtauav did not draw
    are kept unless ``overwrite``.

    Args:
        dataset: the dataset directory; its writer lock is held throughout.
        mosaic_path: the orthomosaic to render from.
        poses_path: the pose file.
        options: the RenderOptions (default: every default).
        overwrite: redraw every view, and draw over files gtauav did not draw.
        executor: draw the views on this cluster/executor.py Executor (--dask); default ``options.workers`` local
            threads.

    Returns:
        The RenderSummary; refused rows and failed views are in it and in drone/render_rejects.csv.

    Raises:
        InputError: no view rendered or kept.
    """
    o = options or RenderOptions()
    size, style, seed, dem, dsm, alt_ref = o.size, o.style, o.seed, o.dem, o.dsm, o.alt_ref
    sun_spec = _check_options(style, size, o.sun, dem or dsm)
    t0 = time.perf_counter()
    poses = load_poses(poses_path, o.camera)
    digests = poses.digests()  # of the rows as read, before any CRS conversion (pair takes them there too)
    out_dir = Path(dataset) / "drone" / "images"
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out_dir)
    ok = np.flatnonzero(poses.ok)
    with open_mosaic(mosaic_path) as mosaic:
        crs_wkt = mosaic.crs_wkt
    source = ViewSource.of(mosaic_path, dem, crs_wkt, dsm)
    tex = source.texture()  # kept: local threads draw from this one
    if poses.lat is not None:  # lon/lat poses (e.g. from `poses from-images`) into the mosaic's CRS, as pair does
        poses.x[ok], poses.y[ok] = lonlat_to_dataset(poses.lon[ok], poses.lat[ok], crs_wkt, str(poses_path))
    source = replace(source, bounds=tuple(tex.bounds))
    cam_z = _camera_heights(poses, source, alt_ref)
    jobs, escaping = _inside(_view_jobs(poses, np.flatnonzero(poses.ok), size, cam_z), out_dir)
    settings, suns = _view_settings(jobs, mosaic_path, style, seed, (dem, dsm), alt_ref, sun_spec)
    todo, redrawn, unrecorded = _views_to_draw(jobs, out_dir, read_records(dataset), digests, settings, overwrite)
    journal = Journal(dataset)
    journal.pending(j[0]["image"] for j in todo)
    failed = [(j[0]["image"], f"{out_dir / j[0]['image']} leads outside {out_dir} (a symlink); not written")
              for j in escaping]
    # local threads unless given an executor (--dask), which its owner closes
    with nullcontext(executor) if executor is not None else open_executor(workers=o.workers) as running:
        failed += _draw(todo, source, style, seed, out_dir, running, sun_spec,
                        lambda job: journal.done(job[0]["image"], digests[job[3]], settings[job[0]["image"]],
                                                 out_dir / job[0]["image"], suns[job[0]["image"]]))
    journal.close()
    source.release()
    remove_stale_temporaries(out_dir)  # a worker killed mid-write leaves one; all are done, and we hold the lock
    write_records(dataset, read_records(dataset))
    _stale_pairs(Path(dataset), poses_path)
    seconds = time.perf_counter() - t0
    for name, why in failed[:5]:
        log.warning(f"not rendered: {why}")
    refused = [(str(poses.image[i]), f"pose row {i + 1}: {poses.reason[i]}") for i in np.flatnonzero(~poses.ok)]
    rejects = _write_rejects(Path(dataset) / "drone" / "render_rejects.csv", refused + failed)
    summary = RenderSummary(len(todo) - len(failed) + len(escaping), len(jobs) - len(todo), len(refused), len(failed),
                            refused + failed, rejects, seconds, out_dir, redrawn, unrecorded)
    if summary.rendered + summary.kept == 0:
        raise InputError(f"no view rendered: {summary.refused_rows} pose rows refused, {summary.failed} views failed, "
                         f"e.g. {summary.reasons[0][1] if summary.reasons else 'no poses'}; every reason in {rejects}")
    return summary


def _stale_pairs(dataset: Path, poses_path: Path) -> None:
    """Mark the pairing stale when views it paired now show other poses than its queries' (another pose file
    rendered after `gtauav pair`): eval, train and localize then refuse it instead of scoring views against
    another flight's labels."""
    queries = Dataset(dataset).table_path("queries")
    if not queries.exists():
        return
    try:
        q = read_table(queries, ["image", "pose_digest"], what="queries table").to_pydict()
    except DatasetError:
        return  # a table written before pose digests, or damaged: pair and validate say so
    records = read_records(dataset)
    other = [n for n, d in zip(q["image"], q["pose_digest"])
             if view_mismatch(records.get(n), dataset / "drone" / "images" / n, d) == "other pose"]
    if other:
        paired = (read_manifest(dataset).get("pairing") or {}).get("arguments", {}).get("poses", "its pose file")
        mark_stale(dataset, "pairing", f"{len(other)} of its drone views, e.g. {other[0]}, were redrawn from other "
                   f"poses ({poses_path}) after pairing with {paired}",
                   f"pair with the poses the views show (`gtauav pair {dataset} --poses {poses_path} --overwrite`), "
                   f"or render {paired} again")
        log.warning(f"{dataset}: {len(other)} paired view(s) now show the poses of {poses_path}; the pairs are stale "
                    "until `gtauav pair` runs with that file")


def _check_options(style: str, size, sun: str | None, surface) -> Sun | str | None:
    """Refuse an unknown style, an empty size or a sun without a DEM or DSM (``surface``); the sun spec views are
    lit by."""
    if style not in STYLES:
        raise UsageError(f"--style {style!r}: choose one of {', '.join(STYLES)}")
    if size is not None and (size[0] < 1 or size[1] < 1):
        raise UsageError(f"--size {size[0]}x{size[1]}: both sides must be at least 1 pixel")
    if sun is not None and surface is None:
        raise UsageError(f"--sun {sun}: needs --dem or --dsm (flat ground is lit alike everywhere, and casts no "
                         "shadow)")
    return parse_sun("random" if sun is None else sun) if surface is not None else None


def _view_settings(jobs, mosaic_path: Path, style: str, seed: int, surfaces, alt_ref: str,
                   sun_spec) -> tuple[dict, dict]:
    """Each view's settings digest (what it is drawn from and how: a change redraws it) and its sun; ``surfaces``
    is (dem, dsm), either None."""
    common = {"mosaic": {k: v for k, v in file_fingerprint(mosaic_path).items() if k != "mtime_ns"},
              "style": style, "renderer": RENDER_VERSION}
    dem, dsm = surfaces
    on_terrain = dem is not None or dsm is not None
    if on_terrain:  # only then, so views drawn on flat ground keep their records
        common |= {"alt_ref": alt_ref}
        common |= {name: {k: v for k, v in file_fingerprint(f).items() if k != "mtime_ns"}
                   for name, f in (("dem", dem), ("dsm", dsm)) if f is not None}
    # on terrain the camera's height (from the row's alt_ref and take-off point) and the sun decide the view too
    suns = {j[0]["image"]: view_sun(sun_spec, seed, j[3]) for j in jobs}
    settings = {j[0]["image"]: _digest({**common, "size": [j[1], j[2]], "style_seed": seed * 1_000_003 + j[3],
                                        **({"cam_z": j[0]["cam_z"]} if "cam_z" in j[0] else {}),
                                        **({"sun": _sun_list(suns[j[0]["image"]])} if on_terrain else {})})
                for j in jobs}
    return settings, suns


def _inside(jobs: list, out_dir: Path) -> tuple[list, list]:
    """The jobs whose view lands inside ``out_dir``, and those a symlink there would lead out of it."""
    root = out_dir.resolve()
    inside = [(out_dir / j[0]["image"]).resolve().is_relative_to(root) for j in jobs]
    return [j for j, ok in zip(jobs, inside) if ok], [j for j, ok in zip(jobs, inside) if not ok]


def _camera_heights(poses, source: ViewSource, alt_ref: str) -> np.ndarray | None:
    """Each row's camera height in the DEM's datum, measured from the DEM (or the DSM without one); None on flat
    ground. Rows whose height cannot be known, or whose alt_ref needs a DEM that is not given, are refused."""
    if source.dem is None and source.dsm is None:
        poses.refuse_datums_without_dem(alt_ref)
        return None
    terrain = source.ground()
    rows = np.flatnonzero(poses.ok)
    cam_z, why = np.full(len(poses), np.nan), np.full(len(poses), None, dtype=object)
    cam_z[rows], why[rows] = poses.camera_heights(rows, terrain, source.crs_wkt, alt_ref)
    poses.refuse(why != None, lambda i: why[i])  # noqa: E711
    return cam_z


@dataclass(frozen=True)
class ViewSource:
    """What a view is drawn from, as plain data a worker opens once (cluster/cache.py): the mosaic's texture and,
    with a DEM or DSM, the surfaces over the mosaic."""

    mosaic: str
    dem: str | None = None
    crs_wkt: str | None = None
    bounds: tuple | None = None
    stamp: tuple = ()  # the files' sizes and mtimes: a file changed since is read again
    dsm: str | None = None

    @classmethod
    def of(cls, mosaic: Path, dem: Path | None, crs_wkt: str | None, dsm: Path | None = None) -> "ViewSource":
        """The source of a run's views.

        Args:
            mosaic: the orthomosaic.
            dem: the DEM, or None.
            crs_wkt: the mosaic's CRS.
            dsm: the DSM, or None.

        Returns:
            The ViewSource (absolute paths: a worker's working directory may differ), bounds still unset.
        """
        files = [Path(f) for f in (mosaic, dem, dsm) if f]
        stamp = tuple((f.stat().st_size, f.stat().st_mtime_ns) if f.exists() else None for f in files)
        absolute = [str(Path(f).resolve()) if f else None for f in (dem, dsm)]
        return cls(str(Path(mosaic).resolve()), absolute[0], crs_wkt, None, stamp, absolute[1])

    def texture(self) -> Texture:
        """The mosaic's texture, read once per worker process."""
        def read():
            with open_mosaic(Path(self.mosaic)) as mosaic:
                return Texture.from_mosaic(mosaic)
        return shared(self._texture_key(), read)

    def _texture_key(self) -> tuple:
        return "texture", self.mosaic, self.stamp[:1]

    def release(self) -> None:
        """Give back what this process keeps of it (the coordinator, once its own threads are done)."""
        forget(self._texture_key(), ("surface", self, self.dsm or self.dem), ("surface", self, self.dem or self.dsm))

    def terrain(self):
        """The surface each pixel's ray meets: the DSM, else the DEM (None without either), read once per worker
        process."""
        return self._surface(self.dsm or self.dem)

    def ground(self):
        """The surface the altitudes are measured from: the DEM, else the DSM."""
        return self._surface(self.dem or self.dsm)

    def _surface(self, path: str | None):
        if path is None:
            return None
        return shared(("surface", self, path), lambda: open_dem(Path(path), self.crs_wkt, self.bounds))


@dataclass(frozen=True)
class DrawChunk:
    """A few views to draw: their jobs (pose, width, height, row), where from, in what style, to which folder."""

    source: ViewSource
    jobs: tuple
    style: str
    seed: int
    out_dir: str
    sun: Sun | str | None = None  # parse_sun's: each view's own is view_sun(sun, seed, row)

    def label(self) -> str:
        """How an error names it."""
        return f"rendering views {self.jobs[0][0]['image']}..{self.jobs[-1][0]['image']}"


def draw_chunk(chunk: DrawChunk) -> list[str | None]:
    """Draw and write a chunk's views (on a worker); each view's reason when it could not be written, else None.

    Args:
        chunk: the DrawChunk.

    Returns:
        One entry per job, in order.
    """
    tex, terrain, out_dir = chunk.source.texture(), chunk.source.terrain(), Path(chunk.out_dir)
    reasons = []
    for pose, w, h, row in chunk.jobs:
        try:  # a view off the mosaic, or a file OpenCV cannot write, is that view's failure, not the run's
            img = render_view(tex, pose, w, h, terrain, view_sun(chunk.sun, chunk.seed, row))
            img = apply_style(img, chunk.style, chunk.seed * 1_000_003 + row)
            with atomic_path(out_dir / pose["image"]) as tmp:
                if not cv2.imwrite(str(tmp), img[..., ::-1]):
                    raise InputError(f"{out_dir / pose['image']}: OpenCV could not write this image type")
            reasons.append(None)
        except InputError as exc:
            reasons.append(str(exc))
    return reasons


def _draw(todo: list, source: ViewSource, style: str, seed: int, out_dir: Path, executor, sun, done) -> list:
    """Render and write each job's view on ``executor`` in chunks, calling ``done(job)`` as each is written;
    returns the (image, reason) of the views that could not be written."""
    size = max(1, min(VIEWS_PER_CHUNK, len(todo) // (4 * executor.slots)))
    chunks = [DrawChunk(source, tuple(todo[i:i + size]), style, seed, str(out_dir), sun)
              for i in range(0, len(todo), size)]
    failed = []
    with tqdm(total=len(todo), unit="view", desc="rendering", disable=not progress_enabled(), leave=False) as bar:
        for i, reasons in executor.imap(draw_chunk, chunks, label=DrawChunk.label):
            for job, why in zip(chunks[i].jobs, reasons):
                if why is None:
                    done(job)
                else:
                    failed.append((job[0]["image"], why))
            bar.update(len(reasons))
    return failed


@dataclass
class RenderSummary:
    """Views rendered and kept from an earlier run, pose rows refused, views that failed (with reasons)."""

    rendered: int
    kept: int
    refused_rows: int
    failed: int
    reasons: list[tuple[str, str]]  # (image, reason), also in ``rejects``
    rejects: Path
    seconds: float
    out: Path
    redrawn: int = 0  # of ``rendered``: views whose pose or settings changed since they were drawn
    unrecorded: int = 0  # of ``kept``: files without a render record, kept as they are

    def lines(self) -> list[str]:
        """The summary gtauav render logs."""
        redrawn = f" ({self.redrawn} redrawn: their pose or settings changed)" if self.redrawn else ""
        unrecorded = f" ({self.unrecorded} without a render record)" if self.unrecorded else ""
        return [f"rendered {self.rendered}{redrawn}, kept {self.kept} from an earlier run{unrecorded}, "
                f"{self.refused_rows} pose rows refused, {self.failed} failed; {self.seconds:.1f} s"]


def _view_jobs(poses, ok, size, cam_z=None) -> list[tuple[dict, int, int, int]]:
    """(pose with intrinsics at the output size, and the camera's height on terrain, width, height, row) of every
    usable row."""
    jobs = []
    for i in ok:
        w, h = size if size is not None else (int(poses.width[i]), int(poses.height[i]))
        fx, fy, cx, cy = resolve_intrinsics(poses.fx[i], poses.fy[i], poses.cx[i], poses.cy[i], poses.hfov[i],
                                            poses.vfov[i], poses.width[i], poses.height[i], w, h)
        pose = dict(image=poses.image[i], x=poses.x[i], y=poses.y[i], alt=poses.alt[i], roll=poses.roll[i],
                    pitch=poses.pitch[i], yaw=poses.yaw[i], fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy))
        if cam_z is not None:
            pose["cam_z"] = float(cam_z[i])
        jobs.append((pose, w, h, int(i)))
    return jobs


def _write_rejects(path: Path, reasons: list[tuple[str, str]]) -> Path:
    """drone/render_rejects.csv with the (image, reason) rows of this run (none: no file)."""
    path.unlink(missing_ok=True)
    if reasons:
        with atomic_path(path) as tmp:
            csv.write_csv(pa.table({"image": [b[0] for b in reasons], "reason": [b[1] for b in reasons]}), tmp)
    return path


def _views_to_draw(jobs, out_dir: Path, records: dict, digests, settings: dict, overwrite: bool):
    """The jobs to draw (missing views, views whose pose, settings or file changed since their record, every
    view with ``overwrite``), how many of them are redrawn, and how many files without a record are kept."""
    todo, redrawn, unrecorded = [], 0, 0
    for j in jobs:
        name, path = j[0]["image"], out_dir / j[0]["image"]
        rec = records.get(name)
        if overwrite or not path.exists():
            todo.append(j)
        elif rec is None:
            unrecorded += 1  # not drawn by gtauav render (or by an older one): kept, never drawn over
        elif not (drawn_as(rec, path) and rec["pose_digest"] == digests[j[3]] and rec["settings_digest"] == settings[name]):
            todo.append(j)
            redrawn += 1
    if unrecorded:
        log.warning(f"{unrecorded} view(s) in {out_dir} have no render record (copied in, or drawn by an older "
                    "gtauav): kept as they are; pass --overwrite to draw them from these poses")
    return todo, redrawn, unrecorded


def _sun_list(sun: Sun | None) -> list | None:
    """A view's sun as its settings and record hold it: [azimuth, elevation] in degrees, or None."""
    return None if sun is None else [round(sun.azimuth, 6), round(sun.elevation, 6)]


def _digest(settings: dict) -> str:
    return hashlib.blake2b(json.dumps(settings, sort_keys=True).encode(), digest_size=8).hexdigest()
