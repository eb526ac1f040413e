"""`gtauav track`: a position for every frame of a drone video, without GPS, on an index's map.

Per processed frame (``--fps`` of them a second of video; docs/video.md):

1. **Flow.** Corners tracked from the previous frame with pyramidal Lucas-Kanade (forward and
   back, the pairs that return within a pixel kept), a homography fitted with RANSAC; the frame's
   image-to-ground map is the previous one composed with it (ground-plane homographies chained
   from frame to frame).
2. **Map.** At a keyframe (the first, then every ``--key-every`` seconds, or sooner when the
   chain's drift estimate passes ``--drift-bound`` metres, or when the flow is lost) the frame is
   matched against the map as `locate` matches a photo (matching/run.py, the best matcher
   installed): among the tiles around the predicted footprint, or with no prediction yet the
   index's retrieval. A fix re-anchors the chain.
3. **Gate.** A fix is taken when it lies within both 90% radii of the chain's prediction (the track's,
   which grows with the distance flown since the last fix at the drift rate the flight shows, and the
   fix's own); a fix beyond them waits for the next keyframe, and is taken (with it) only when that one
   agrees with it. After ``RELOCALIZE_AFTER`` keyframes in a row without a fix, the next one is matched
   against the index's retrieval over the whole map (a re-localization); while the track's radius is
   larger than the view, retrieval among the tiles within it joins the tiles around the prediction.
4. **Solve.** Every stretch between two fixes is re-solved at the end (locate/trajectory.py): moved by
   the disagreement found at its end, in proportion to the distance flown (a chain over relief drifts by
   a bias), and each frame given its 90% radius (``uncertainty_m``).

The telemetry beside the video (DJI .SRT, interop/srt.py) gives each frame's height above the
take-off point, gimbal attitude and focal length; its latitudes and longitudes are never read
(``--altitude``, ``--assume-nadir`` and ``--hfov`` stand in for what it lacks). OUT holds
track.parquet (GeoParquet points) and track.csv (frame, time_s, lat, lon, x, y, heading_deg,
source map | flow | none, uncertainty_m (a 90% radius), jump), track.gpx, track.geojson, keyframes/ and
summary.json (written last).
"""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely
from pyarrow import csv
from tqdm import tqdm

from ..errors import InputError, UsageError
from ..geo.camera import Intrinsics, intrinsics_from_fov
from ..geo.crs import lonlat_to_dataset, on_earth
from ..geo.footprint import footprints
from ..interop.photos import find_photos
from ..interop.srt import read_srt
from ..interop.video import check_rate, chosen_frames, interpolate, open_video, read_frames
from ..log import get_logger, progress_enabled
from ..matching.estimate import QueryCamera, apply, attitude_from, nadir_pixel
from ..matching.match import Matching, MatchOptions
from ..matching.run import Candidate, QueryJob, localize_query
from ..pairing.iou import polygon_area
from ..tables.atomic import atomic_path, write_text_atomic
from ..tables.geoparquet import write_table
from ..tables.images import header_size, read_image
from ..tables.lock import locked, reader_lock
from ..tables.reports import SUMMARY_JSON, TRACK_CSV, TRACK_GEOJSON, TRACK_GPX, TRACK_PARQUET, TRACK_TABLE, check_written
from ..tiles.maps import lonlat_wkt
from . import trajectory
from .index import open_index, output_beside
from .run import _Gallery, _model

log = get_logger("track")
FLOW_SIDE = 480  # pixels of the longer side the flow runs at
MIN_FLOW = 20  # tracked corners a homography needs
RETRIEVAL_K = 20  # tiles matched when nothing predicts where the frame is (the first keyframe), as locate
KEYFRAMES = "keyframes"  # the folder of the keyframes matched to the map, beside track.csv
_KEYFRAME_NAME = re.compile(r"\d{6,}\.jpg")
RELOCALIZE_AFTER = 5  # keyframes in a row without a fix, after which the next one searches the whole map
PRIOR_RADIUS = 30.0  # metres: how far --start may be from the first frame
PRIOR_SPEED = 15.0  # m/s: how fast the radius around --start grows until the first fix


@dataclass
class TrackOptions:
    """`gtauav track`'s settings."""

    fps: float = 10.0  # frames processed per second of video
    key_every: float = 2.0  # seconds between map fixes
    drift_bound: float = 6.0  # metres: an earlier keyframe when the chain's drift estimate passes it
    top_k: int = 6  # tiles matched at a keyframe
    match: MatchOptions = field(default_factory=MatchOptions)
    hfov: float | None = None
    altitude: float | None = None
    assume_nadir: bool = False
    start: tuple[float, float] | None = None  # (lat, lon) of the first frame, when known
    near: tuple[float, float] | None = None  # (lat, lon): retrieval only among the tiles within ``radius`` of it
    radius: float | None = None
    max_speed: float = 40.0  # m/s: a step faster than this is flagged as a jump
    device: str | None = None

    def validate(self) -> None:
        """Refuse values track cannot use, naming the option."""
        self.match.validate()
        for name in ("fps", "key_every", "drift_bound", "max_speed"):
            if not getattr(self, name) > 0:
                raise UsageError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be positive")
        if self.top_k < 1:
            raise UsageError(f"--top-k {self.top_k}: must be at least 1")
        if (self.near is None) != (self.radius is None):
            raise UsageError("--near LAT,LON and --radius M go together (metres around it where the flight is)")
        for flag, point in (("--start", self.start), ("--near", self.near)):  # nan,nan and 91,0 were taken, unused
            if point is not None and not on_earth(*point):
                raise UsageError(f"{flag} {point[0]},{point[1]}: give LAT,LON in degrees (latitude within +-90, "
                                 "longitude within +-180)")


@dataclass
class Frame:
    """One processed frame: its camera, and what the tracker made of it."""

    index: int
    time: float
    camera: QueryCamera
    g: np.ndarray | None = None  # image-to-ground map (pixel edges -> metres)
    source: str = "none"
    raw: np.ndarray | None = None  # the point under the camera, from g
    fix: np.ndarray | None = None  # a map fix, when one was taken
    inliers: int = 0
    reason: str | None = None
    h: np.ndarray | None = None  # the flow's homography from this frame's pixels to the previous frame's
    back: int = 0  # frames this one was carried back from the first fix (0: not carried back)
    predicted: bool = False  # moved by the held velocity (no flow)
    pred: np.ndarray | None = None  # at a fix that re-anchored the chain: the chain's position before it
    restart: bool = False  # a fix the chain started again from (it was not the place the first fixes said)
    late: bool = False  # a fix taken at the next keyframe, when that one agreed: the chain was not re-anchored here


@locked("out", reads=("index_path",))
def track(index_path: Path, video: Path, out: Path, opts: TrackOptions, srt: Path | None = None, model=None,
          checkpoint: Path | None = None, overwrite: bool = False, poses: Path | None = None) -> dict:
    """`gtauav track`: a trajectory for every processed frame of VIDEO (module docstring).

    Args:
        index_path: a `gtauav index` folder; reader locks are held on it and its dataset.
        video: the drone video, or a folder of its frames (in name order, ``opts.fps`` a second).
        out: the track folder.
        opts: the TrackOptions.
        srt: its telemetry (default: the .SRT beside it); only heights, attitude and focal length are read.
        model: the index's model in memory; or
        checkpoint: its checkpoint (default: what the index recorded).
        overwrite: replace a track in ``out``.
        poses: for a folder of frames, their pose file (`poses from-video`): heights, attitude, field of view
            and times; its positions are never read.

    Returns:
        summary.json's content.
    """
    opts.validate()
    out = Path(out)
    ds = output_beside(index_path, out, "track")
    if (out / TRACK_CSV).exists() and not overwrite:
        raise InputError(f"{out / TRACK_CSV} exists; pass --overwrite to replace this track")
    with reader_lock(ds.path):
        return _track(index_path, Path(video), out, opts, srt, model, checkpoint, poses)


def clear_previous(out: Path) -> None:
    """Remove what an earlier track in ``out`` wrote that this one may not write again (--overwrite): its GPX and
    GeoJSON (written only for a track with positions on a georeferenced map) and its keyframe images (only the
    names the tracker gives them: NNNNNN.jpg)."""
    for name in (TRACK_GPX, TRACK_GEOJSON):
        (out / name).unlink(missing_ok=True)
    keys = out / KEYFRAMES
    if keys.is_dir():
        for entry in keys.iterdir():
            if _KEYFRAME_NAME.fullmatch(entry.name) and entry.is_file():
                entry.unlink()


def _track(index_path, source, out, opts, srt, model, checkpoint, poses) -> dict:
    t0 = time.perf_counter()
    index = open_index(index_path)
    gallery = _Gallery(index)
    if source.is_dir() and srt is not None:  # each was ignored: say so rather than track without it
        raise UsageError(f"--srt {srt}: {source} is a folder of frames; their poses come with --poses P.csv")
    if not source.is_dir() and poses is not None:
        raise UsageError(f"--poses {poses}: {source} is a video; its telemetry comes with --srt (or the .SRT beside it)")
    frames_in = _folder_frames(source, poses, opts) if source.is_dir() else _video_frames(source, srt, opts)
    matching = Matching(opts.match)
    keys = out / KEYFRAMES
    clear_previous(out)
    keys.mkdir(parents=True, exist_ok=True)
    tracker = _Tracker(gallery, index, matching, opts, keys, lambda: _model(index, model, checkpoint))
    bar = tqdm(total=frames_in.count, desc="tracking", unit="frame", disable=not progress_enabled(), leave=False)
    try:
        for k, when, cam, image in frames_in:
            tracker.step(Frame(k, float(when), cam), image)
            bar.update()
    finally:
        frames_in.close()
        bar.close()
    frames = tracker.frames
    _backfill(frames)
    rows, found = _rows(frames, opts)
    seconds = time.perf_counter() - t0
    summary = _summary(index, source, frames_in.telemetry, rows, opts, seconds, frames_in.duration)
    summary.update(keyframes=tracker.keyframes, fixes_refused=tracker.counts["fixes_refused"],
                   relocalizations=tracker.counts["relocalizations"], restarts=tracker.counts["restarts"],
                   drift_rate_m_per_m=found["drift_rate"], drift_observations=found["drift_observations"],
                   longest_without_fix_s=found["longest_without_fix_s"], uncertainty="90% radius, metres",
                   seconds_flow=tracker.seconds["flow"], seconds_map=tracker.seconds["map"],
                   seconds_per_keyframe=tracker.seconds["map"] / max(tracker.keyframes, 1))
    (out / SUMMARY_JSON).unlink(missing_ok=True)
    _write(out, rows, gallery)
    write_text_atomic(out / SUMMARY_JSON, json.dumps(summary, indent=2) + "\n")
    return summary


@dataclass
class _Frames:
    """Frames to track, in order: (index, time in s, camera, BGR image) from a video or a folder."""

    items: object  # the iterator
    count: int
    duration: float
    telemetry: Path | None
    close: object = lambda: None

    def __iter__(self):
        return iter(self.items)


def _video_frames(video: Path, srt: Path | None, opts: TrackOptions) -> _Frames:
    """A video's frames at --fps, each with the camera its telemetry (the .SRT beside it) gives."""
    srt = srt or next((p for p in (video.with_suffix(".SRT"), video.with_suffix(".srt")) if p.is_file()), None)
    tel = None if srt is None else read_srt(srt).usable()  # read before the video is opened: a refusal leaks nothing
    cap, info = open_video(video)
    try:
        idx = chosen_frames(info, every=1.0 / opts.fps)
        if tel is not None:
            check_rate(info, tel, srt)
    except (InputError, UsageError):
        cap.release()
        raise
    values = {} if tel is None else interpolate(tel, idx / info.fps)[0]
    n = len(idx)
    get = lambda k: values.get(k, np.full(n, np.nan))  # noqa: E731
    height = np.where(np.isfinite(get("rel_alt")), get("rel_alt"), get("altitude"))
    w, h = info.width, info.height
    diag = math.hypot(36.0, 24.0) * w / math.hypot(w, h)  # a 35 mm equivalent on the frame's diagonal
    with np.errstate(divide="ignore", invalid="ignore"):
        hfov = np.degrees(2 * np.arctan(diag / (2 * get("focal_len"))))
    cams = _cameras(info.path, w, h, height, get("gimbal_roll"), get("gimbal_pitch"), get("gimbal_yaw"), hfov, opts)
    items = ((k, t, cams[i], image) for i, ((k, image), t) in enumerate(zip(read_frames(cap, info, idx), idx / info.fps)))
    return _Frames(items, n, info.duration, srt, cap.release)


def _folder_frames(folder: Path, poses: Path | None, opts: TrackOptions) -> _Frames:
    """A folder's images in name order, --fps of them a second, each with the camera of its row in ``poses``
    (a pose file such as `poses from-video` writes: image, alt, roll, pitch, yaw, hfov, and time_s when
    there; never its positions) or of the options."""
    paths = sorted(find_photos(folder, False), key=lambda p: p.name)
    if not paths:
        raise InputError(f"{folder}: no images")
    w, h, _ = header_size(paths[0])
    n = len(paths)
    col = {k: np.full(n, np.nan) for k in ("alt", "roll", "pitch", "yaw", "hfov", "time_s")}
    if poses is not None:
        table = csv.read_csv(poses).to_pydict()
        if "image" not in table:
            raise InputError(f"{poses}: no image column; give the pose file `poses from-video` wrote for these frames")
        row = {str(name): i for i, name in enumerate(table["image"])}
        for k in col:
            if k in table:
                col[k] = np.array([np.nan if row.get(p.name) is None or table[k][row[p.name]] is None
                                   else float(table[k][row[p.name]]) for p in paths])
    times = np.where(np.isfinite(col["time_s"]), col["time_s"], np.arange(n) / opts.fps)
    if n > 1 and not np.all(np.diff(times) > 0):  # reversed or equal times gave 1 keyframe in 40 and a backward GPX
        k = int(np.flatnonzero(np.diff(times) <= 0)[0])
        raise InputError(f"{poses}: time_s goes from {times[k]:g} s at {paths[k].name} to {times[k + 1]:g} s at "
                         f"{paths[k + 1].name}; the frames are taken in name order, so their times must rise")
    cams = _cameras(folder, w, h, col["alt"], col["roll"], col["pitch"], col["yaw"], col["hfov"], opts)

    def items():
        for i, p in enumerate(paths):
            image = read_image(p)
            if image.shape[:2] != (h, w):
                raise InputError(f"{p}: {image.shape[1]} x {image.shape[0]}, but the first frame is {w} x {h}; "
                                 "frames of one flight share a size")
            yield i, times[i], cams[i], image

    return _Frames(items(), n, float(times[-1] - times[0]), poses)


def _cameras(source: Path, w: int, h: int, height, roll, pitch, yaw, hfov, opts: TrackOptions) -> list[QueryCamera]:
    """Each frame's camera from what its telemetry or pose gives (NaN where nothing does) and the options
    (--altitude, --assume-nadir, --hfov fill what is missing); a UsageError naming what no frame has."""
    if opts.altitude is not None:
        height = np.where(np.isfinite(height), height, opts.altitude)
    if opts.assume_nadir:
        pitch, roll = np.where(np.isfinite(pitch), pitch, -90.0), np.where(np.isfinite(roll), roll, 0.0)
    if opts.hfov is not None:
        hfov = np.where(np.isfinite(hfov), hfov, opts.hfov) if source.is_dir() else np.full(len(height), opts.hfov)
    if not np.isfinite(hfov).any():
        raise UsageError(f"{source}: no telemetry gives the focal length; give the video's --hfov")
    if not np.isfinite(height).any():
        raise UsageError(f"{source}: no telemetry gives the height above the ground; give --altitude M")
    if not np.isfinite(pitch).any():
        raise UsageError(f"{source}: no telemetry gives the gimbal's attitude; --assume-nadir takes the camera as "
                         "looking straight down")
    cams = []
    for i in range(len(height)):
        vfov = math.degrees(2 * math.atan(math.tan(math.radians(hfov[i]) / 2) * h / w))
        fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(hfov[i], vfov, w, h))
        r, p, y = (float(a[i]) for a in (roll, pitch, yaw))
        area = math.nan
        if np.isfinite([height[i], r, p]).all():
            fp = footprints([0.0], [0.0], [height[i]], [r], [p], [0.0], Intrinsics(fx, fy, cx, cy, w, h), 1e5)
            area = float(abs(polygon_area(fp.corners))[0]) if fp.ok[0] else math.nan
        cams.append(QueryCamera(w, h, fx, fy, cx, cy, r, p, y if np.isfinite(y) else math.nan, area, float(height[i])))
    return cams


class _Tracker:
    """The frame-to-frame state: the previous frame's grey image, its image-to-ground map (the chain), the
    distance flown since the last fix, the fixes and the keyframe schedule."""

    def __init__(self, gallery: _Gallery, index, matching: Matching, opts: TrackOptions, keys: Path, model):
        self.gallery, self.index, self.matching, self.opts, self.keys = gallery, index, matching, opts, keys
        self.model, self._model = None, model
        self.prev = None  # the previous frame, grey, at the flow's scale
        self.g = None  # the chain: the last frame's image-to-ground map
        self.velocity = None  # m/s of the point under the camera, from the last flow steps (held without flow)
        self.flown = 0.0  # metres along the chain since the last fix (a held velocity's steps weighted)
        self.last_key = -math.inf
        self.last_time = None
        self.last_fix = None  # xy of the last fix taken
        self.prior = None
        self.seconds = {"flow": 0.0, "map": 0.0}
        self.pending = None  # (frame, time, offset from the chain, inliers, fix) of the last keyframe's refused fix
        self.confirmed = opts.start is not None  # two fixes by retrieval agree (or the user gave the start)
        self.fix_inliers: list[int] = []  # of the accepted map fixes
        self.observed: list[float] = []  # the flight's drift rates so far (trajectory.drift_observations)
        self.failed = 0  # keyframes in a row without a fix
        self.counts = {"keyframes": 0, "fixes_refused": 0, "relocalizations": 0, "restarts": 0}
        self.frames: list[Frame] = []
        if opts.start is not None:
            wkt = next(iter(gallery.crs.values()))
            x, y = lonlat_to_dataset(np.array([opts.start[1]]), np.array([opts.start[0]]), wkt, "--start")
            self.prior = np.array([x[0], y[0]])

    @property
    def keyframes(self) -> int:
        """Keyframes matched against the map."""
        return self.counts["keyframes"]

    def radius(self) -> float:
        """The track's 90% radius now: a fix's, and the drift of the distance flown since the last one."""
        return trajectory.R_FIX + trajectory.drift_rate(self.observed) * self.flown

    def step(self, fr: Frame, image: np.ndarray) -> Frame:
        """Place one frame: flow from the previous one, a map fix when one is due."""
        import cv2

        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        scale = min(1.0, FLOW_SIDE / max(grey.shape))
        small = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else grey
        dt = 0.0 if self.last_time is None else fr.time - self.last_time
        t0 = time.perf_counter()
        before = _under(self.g, fr.camera) if self.g is not None else None
        if self.prev is not None:
            h = fr.h = _flow(self.prev, small, scale)
            if h is not None and self.g is not None:
                g = self.g @ h
                if (moved := _under(g, fr.camera)) is not None:
                    fr.g, fr.source, fr.raw = g, "flow", moved
        if fr.g is None and self.g is not None and self.velocity is not None:  # no flow: the velocity held
            shift = np.eye(3)
            shift[:2, 2] = self.velocity * dt
            fr.g, fr.predicted = shift @ self.g, True
            fr.raw = _under(fr.g, fr.camera)
        if fr.raw is not None and before is not None:
            step = float(np.hypot(*(fr.raw - before)))
            self.flown += step * (trajectory.PREDICTED_WEIGHT if fr.predicted else 1.0)
            if fr.source == "flow" and dt > 0:
                v = (fr.raw - before) / dt
                self.velocity = v if self.velocity is None else 0.7 * self.velocity + 0.3 * v
        self.seconds["flow"] += time.perf_counter() - t0
        since = fr.time - self.last_key
        soon = since >= self.opts.key_every / 4 - 1e-6  # drifting or lost: try again sooner, not at every frame
        need_key = since >= self.opts.key_every - 1e-6 or (soon and (
            fr.g is None or self.radius() - trajectory.R_FIX > self.opts.drift_bound))
        if need_key:
            t0 = time.perf_counter()
            self._key(fr, image)
            self.seconds["map"] += time.perf_counter() - t0
            self.counts["keyframes"] += 1
        self.prev, self.last_time = small, fr.time
        if fr.g is not None:
            self.g = fr.g
        self.frames.append(fr)
        return fr

    def _key(self, fr: Frame, image: np.ndarray) -> None:
        import cv2

        path = self.keys / f"{fr.index:06d}.jpg"
        cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, 92])
        whole_map = self.failed >= RELOCALIZE_AFTER and self.confirmed
        if whole_map:  # lost for too long: a re-localization
            self.counts["relocalizations"] += 1
            self.failed = 0
        rows = self._candidates(fr, path, whole_map)
        cam = fr.camera
        if not np.isfinite(cam.yaw) and fr.g is not None:  # no gimbal yaw: the heading the chain carries
            att = attitude_from(fr.g, cam)
            cam = cam if att is None else QueryCamera(**{**asdict(cam), "yaw": att.heading})
        cands = [Candidate(r + 1, self.gallery.paths[g], tuple(float(v) for v in self.gallery.bounds[g]))
                 for r, g in enumerate(rows)]
        # with nothing to check it against (the first fixes, a re-localization) a fix must carry its own evidence
        res = localize_query(QueryJob(0, str(path), cam, cands), self.matching, "camera",
                           trust=fr.raw is None or whole_map or not self.confirmed)
        self.last_key = fr.time
        if not res.localized:
            fr.reason = res.reason
            self.failed += 1
            return
        xy = np.array(res.xy)
        if fr.raw is not None and not self._takes(fr, xy, res.inliers):
            self.failed += 1
            self.counts["fixes_refused"] += 1
            return
        self.failed = 0
        self.fix_inliers.append(res.inliers)
        fr.pred = fr.raw
        fr.fix, fr.inliers, fr.source, fr.raw = xy, res.inliers, "map", xy
        fr.g = np.asarray(res.image_to_ground, np.float64).reshape(3, 3)
        self.flown, self.last_fix = 0.0, xy

    def _takes(self, fr: Frame, xy: np.ndarray, inliers: int) -> bool:
        """Whether a fix is taken where the chain already places the frame: within both 90% radii of it, or
        confirming the previous keyframe's refused fix (then that one is taken too); the reason otherwise."""
        offset = xy - fr.raw
        far = float(np.hypot(*offset))
        if not self.confirmed:  # a second fix found by retrieval alone: the same place as the first?
            if far < trajectory.R_FIX + 0.05 * float(np.hypot(*(xy - self.last_fix))):
                self.confirmed = True
                return True
            fr.restart = True  # not the place the first fix said: start again from this one
            fr.reason = (f"the first fixes disagree by {far:.0f} m: the track starts again from this one, confirmed "
                         "when the next keyframe agrees")
            self.counts["restarts"] += 1
            return True
        if far <= self.radius() + trajectory.R_FIX:
            self.pending = None
            return True
        if self._agrees(fr, offset, inliers):
            i, _, _, strength, fix = self.pending
            taken = self.frames[i]
            taken.fix, taken.inliers, taken.source, taken.late = fix, strength, "map", True
            taken.reason = "taken: the next keyframe's fix agrees with it"
            fr.reason = (f"re-solved: this fix and the previous keyframe's agree, {far:.0f} m from the track; the "
                         "stretch since the last fix was moved to meet them")
            self.pending = None
            return True
        self.pending = (len(self.frames), fr.time, offset, inliers, xy)
        fr.reason = (f"map fix {far:.0f} m from the track, beyond its 90% radius {self.radius():.0f} m and the fix's "
                     f"{trajectory.R_FIX:g} m: refused unless the next keyframe agrees")
        return False

    def _agrees(self, fr: Frame, offset: np.ndarray, inliers: int) -> bool:
        """Whether a refused fix confirms the previous keyframe's refused fix: both off the track by the same
        offset (within 3 m and 5%), within three keyframe intervals, each at least as strong as the median fix
        the track was built on."""
        if self.pending is None:
            return False
        _, when, before, strength, _ = self.pending
        floor = float(np.median(self.fix_inliers)) if self.fix_inliers else 0.0
        return (fr.time - when <= 3 * self.opts.key_every + 1e-6 and min(inliers, strength) >= floor
                and float(np.hypot(*(offset - before))) < 3.0 + 0.05 * float(np.hypot(*offset)))

    def _candidates(self, fr: Frame, path: Path, whole_map: bool) -> np.ndarray:
        """Tile rows to match: around the chain's position, with the index's retrieval within the track's radius
        when that is wider than the view; the retrieval over the whole map with nothing to go by (or until two
        fixes confirm where the flight is: a repetitive map can mislead the first), or when ``whole_map`` (a
        re-localization)."""
        side = math.sqrt(fr.camera.footprint_area) if np.isfinite(fr.camera.footprint_area) else 100.0
        centre, radius = None, math.inf
        if fr.raw is not None and self.confirmed:
            centre, radius = fr.raw, self.radius()
        elif fr.raw is None and self.prior is not None:
            centre, radius = self.prior, PRIOR_RADIUS + PRIOR_SPEED * fr.time
        if whole_map:
            centre, radius = None, math.inf
        local = np.zeros(0, int)
        if centre is not None and np.isfinite(centre).all():
            extent = self.gallery.bounds[:, 2] - self.gallery.bounds[:, 0]
            dist = np.hypot(*(self.gallery.xy - centre).T)
            score = dist / extent + np.abs(np.log2(extent / side))
            score[dist > extent] = np.inf  # the tile must hold the centre (or nearly)
            order = np.argsort(score, kind="stable")[: self.opts.top_k]
            local = order[np.isfinite(score[order])]
            if radius <= side / 2:
                return local
            subset = np.flatnonzero(dist <= radius + extent / 2)
        else:
            subset = None if self.opts.near is None else self.gallery.near_lonlat(*self.opts.near, self.opts.radius)
            if subset is not None and not len(subset):
                raise UsageError(f"--near {self.opts.near[0]},{self.opts.near[1]} --radius {self.opts.radius:g}: no "
                                 "tile of the index lies there")
        if self.model is None:
            self.model = self._model()
        from ..encode.embed import embed

        emb = embed(self.model, [path], "drone", batch_size=1, device=self.opts.device)
        found = self.index.search(emb, max(self.opts.top_k, RETRIEVAL_K), subset)[1][0]
        tried = set(local.tolist())
        return np.concatenate([local, [r for r in found if r >= 0 and r not in tried]]).astype(int)


def _under(g: np.ndarray, cam: QueryCamera) -> np.ndarray | None:
    """The point under the camera on the ground, through the image-to-ground map ``g``."""
    p = nadir_pixel(cam.roll, cam.pitch, cam.yaw if np.isfinite(cam.yaw) else 0.0, cam.fx, cam.fy, cam.cx, cam.cy)
    if p is None:
        return None
    pt, w = apply(g, p[None])
    return pt[0] if np.isfinite(pt).all() and w[0] > 0 else None


def _flow(prev, small: np.ndarray, scale: float) -> np.ndarray | None:
    """The homography taking this frame's pixels (full size, pixel edges) to the previous frame's, from corners
    tracked forward and back; None when too few survive."""
    import cv2

    p0 = cv2.goodFeaturesToTrack(prev, maxCorners=500, qualityLevel=0.003, minDistance=7, blockSize=7)
    if p0 is None or len(p0) < MIN_FLOW:
        return None
    p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, small, p0, None, winSize=(21, 21), maxLevel=3)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(small, prev, p1, None, winSize=(21, 21), maxLevel=3)
    good = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((back - p0)[:, 0], axis=1) < 1.0)
    if good.sum() < MIN_FLOW:
        return None
    h, inl = cv2.findHomography(p1[good, 0], p0[good, 0], cv2.RANSAC, 2.0)
    if h is None or inl.sum() < MIN_FLOW:
        return None
    s = np.diag([scale, scale, 1.0])  # full-size pixel edges -> the small image's pixel centres and back
    s[0, 2] = s[1, 2] = 0.5 * scale - 0.5
    return np.linalg.inv(s) @ h @ s


def _backfill(frames: list[Frame]) -> None:
    """Frames before the first map fix, carried back from it by their flow."""
    first = next((i for i, f in enumerate(frames) if f.fix is not None), None)
    if first is None:
        return
    g = frames[first].g
    for i in range(first - 1, -1, -1):
        h = frames[i + 1].h
        if g is None or h is None:
            return
        g = g @ np.linalg.inv(h)
        frames[i].g, frames[i].source, frames[i].back = g, "flow", first - i
        frames[i].raw, frames[i].predicted = _under(g, frames[i].camera), False


def _chain(frames: list[Frame]) -> tuple[trajectory.Chain, np.ndarray]:
    """The tracker's record as locate/trajectory.py takes it, and the constant shifts of the stretches a restart
    overturned (the first fixes were on the wrong place: the flow's shape was right, its anchor not)."""
    n = len(frames)
    raw = np.array([f.raw if f.raw is not None else (np.nan, np.nan) for f in frames], np.float64).reshape(n, 2)
    chain = trajectory.Chain(raw, np.array([f.predicted for f in frames], bool))
    shift = np.zeros((n, 2))
    fixes = [i for i, f in enumerate(frames) if f.fix is not None]
    if fixes:
        chain.first = fixes[0]
    start = 0
    for i in fixes[1:]:
        fr = frames[i]
        if fr.restart:  # the stretch since the last restart was off by as much as this fix is from it
            shift[start:i] += fr.fix - fr.pred
            chain.anchors[i] = np.full(2, np.nan)
            start = i
        elif fr.late:  # taken when the next keyframe agreed: a knot inside its stretch
            chain.knots[i] = fr.fix
        else:  # re-anchored the chain (no prediction: the chain was lost before it)
            chain.anchors[i] = fr.pred if fr.pred is not None else np.full(2, np.nan)
    return chain, shift


def _rows(frames: list[Frame], opts: TrackOptions) -> tuple[list[dict], dict]:
    """One output row per frame: the re-solved position, its 90% radius, the source and a jump flag; and what
    the solution found (the drift rate, the longest stretch without a fix)."""
    chain, shift = _chain(frames)
    s = chain.distance()
    observed = trajectory.drift_observations(chain, s)
    rate = trajectory.drift_rate(observed)
    xy = chain.raw + trajectory.corrections(chain, s) + shift
    radius = trajectory.radii(chain, s, rate)
    rows, last = [], None
    for i, fr in enumerate(frames):
        if not np.isfinite(radius[i]):
            rows.append({"frame": fr.index, "time_s": fr.time, "x": None, "y": None, "heading_deg": None,
                         "source": "none", "uncertainty_m": None, "inliers": fr.inliers, "jump": False,
                         "reason": fr.reason or "nothing placed this frame yet"})
            continue
        x = xy[i]
        att = attitude_from(fr.g, fr.camera) if fr.g is not None else None
        heading = att.heading if att is not None else (None if last is None else float(
            math.degrees(math.atan2(x[0] - last[1][0], x[1] - last[1][1]))) % 360.0)
        jump = last is not None and math.hypot(x[0] - last[1][0], x[1] - last[1][1]) > opts.max_speed * max(
            fr.time - last[0], 1e-3) + radius[i]
        rows.append({"frame": fr.index, "time_s": fr.time, "x": float(x[0]), "y": float(x[1]), "heading_deg": heading,
                     "source": fr.source, "uncertainty_m": float(radius[i]), "inliers": fr.inliers, "jump": bool(jump),
                     "reason": fr.reason})
        last = (fr.time, x)
    fix_times = [fr.time for fr in frames if fr.fix is not None]
    ends = [frames[0].time, *fix_times, frames[-1].time] if frames else [0.0]
    found = {"drift_rate": rate, "drift_observations": len(observed), "longest_without_fix_s": float(max(np.diff(ends)))
             if len(ends) > 1 else 0.0}
    return rows, found


def _summary(index, video, srt, rows, opts, seconds, duration) -> dict:
    placed = [r for r in rows if r["x"] is not None]
    return {"index": str(index.path), "video": str(video), "telemetry": None if srt is None else str(srt),
            "frames": len(rows), "placed": len(placed), "map_fixes": sum(r["source"] == "map" for r in rows),
            "flow": sum(r["source"] == "flow" for r in rows), "none": sum(r["source"] == "none" for r in rows),
            "jumps": sum(r["jump"] for r in rows),
            "median_uncertainty_m": float(np.median([r["uncertainty_m"] for r in placed])) if placed else None,
            "seconds": seconds, "frames_per_second": len(rows) / max(seconds, 1e-9),
            "video_seconds": duration,
            "settings": {**{k: v for k, v in asdict(opts).items() if k != "match"}, **asdict(opts.match)}}


def _write(out: Path, rows: list[dict], gallery: _Gallery) -> None:
    """track.csv, track.parquet (GeoParquet points in lon/lat), track.gpx and track.geojson."""
    map_name = next(iter(gallery.crs))  # a track stays on one map (None for a single-map index)
    lonlat = [gallery.lonlat(map_name, r["x"], r["y"]) if r["x"] is not None else (None, None) for r in rows]
    cols = {k: [r[k] for r in rows] for k in ("frame", "time_s")}
    cols["lat"], cols["lon"] = [ll[1] for ll in lonlat], [ll[0] for ll in lonlat]
    cols.update({k: [r[k] for r in rows] for k in ("x", "y", "heading_deg", "source", "uncertainty_m", "inliers",
                                                    "jump", "reason")})
    types = TRACK_TABLE.fields()  # the declared types: a column of nothing but nulls keeps its type
    table = {k: pa.array(v, type=types[k].type) for k, v in cols.items()}
    with atomic_path(out / TRACK_CSV) as tmp:
        csv.write_csv(pa.table(table), tmp)
    geo = any(ll[0] is not None for ll in lonlat)
    points = np.array([shapely.Point(ll) if ll[0] is not None else None for ll in lonlat], dtype=object) if geo else \
        np.array([shapely.Point(r["x"], r["y"]) if r["x"] is not None else None for r in rows], dtype=object)
    write_table(out / TRACK_PARQUET, table, geometry=points, geometry_column="position",
                crs_wkt=lonlat_wkt() if geo else None)
    check_written(out / TRACK_PARQUET)
    if geo:
        _gpx(out / TRACK_GPX, rows, lonlat)
        _geojson(out / TRACK_GEOJSON, rows, lonlat)


def _gpx(path: Path, rows, lonlat) -> None:
    pts = "".join(f'      <trkpt lat="{ll[1]:.8f}" lon="{ll[0]:.8f}"><time>{_iso(r["time_s"])}</time>'
                  f'<desc>{r["source"]} +-{r["uncertainty_m"]:.1f} m</desc></trkpt>\n'
                  for r, ll in zip(rows, lonlat) if ll[0] is not None)
    text = ('<?xml version="1.0" encoding="UTF-8"?>\n<gpx version="1.1" creator="gtauav track" '
            'xmlns="http://www.topografix.com/GPX/1/1">\n  <trk><name>gtauav track</name>\n    <trkseg>\n'
            f"{pts}    </trkseg>\n  </trk>\n</gpx>\n")
    write_text_atomic(path, text)


def _iso(seconds: float) -> str:
    """Seconds from the video's start as a GPX time (the video's own clock is not known: from the epoch)."""
    whole = int(seconds)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(whole)) + f".{int(round((seconds - whole) * 1000)):03d}Z"


def _geojson(path: Path, rows, lonlat) -> None:
    coords = [[ll[0], ll[1]] for ll in lonlat if ll[0] is not None]
    features = [{"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords},
                 "properties": {"name": "track"}}]
    features += [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [ll[0], ll[1]]},
                  "properties": {k: r[k] for k in ("frame", "time_s", "source", "uncertainty_m", "jump")}}
                 for r, ll in zip(rows, lonlat) if ll[0] is not None]
    write_text_atomic(path, json.dumps({"type": "FeatureCollection", "features": features}) + "\n")
