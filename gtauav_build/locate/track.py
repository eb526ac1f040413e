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
3. **Filter.** A constant-velocity Kalman filter on the point under the camera: each flow step is a
   measurement of the velocity (its noise grows with the step), each map fix one of the position,
   gated (a fix more than 4 sigma from the prediction is refused unless the filter is lost), then
   smoothed backwards (Rauch-Tung-Striebel) over the whole flight.

The telemetry beside the video (DJI .SRT, interop/srt.py) gives each frame's height above the
take-off point, gimbal attitude and focal length; its latitudes and longitudes are never read
(``--altitude``, ``--assume-nadir`` and ``--hfov`` stand in for what it lacks). OUT holds
track.parquet (GeoParquet points) and track.csv (frame, time_s, lat, lon, x, y, heading_deg,
source map | flow | none, uncertainty_m, jump), track.gpx, track.geojson, keyframes/ and
summary.json (written last).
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

from ..errors import InputError, UsageError
from ..geo.camera import Intrinsics, intrinsics_from_fov
from ..geo.crs import lonlat_to_dataset
from ..geo.footprint import footprints
from ..interop.photos import find_photos
from ..interop.srt import read_srt
from ..interop.video import chosen_frames, interpolate, open_video, read_frames
from ..log import get_logger, progress_enabled
from ..matching.estimate import QueryCamera, apply, attitude_from, nadir_pixel
from ..matching.match import Detector, FeatureCache, MatchOptions
from ..matching.run import Candidate, QueryJob, localize_one
from ..pairing.iou import polygon_area
from ..tables.atomic import atomic_path, write_text_atomic
from ..tables.geoparquet import write_table
from ..tables.images import header_size, read_image
from ..tables.lock import locked, reader_lock
from ..tables.reports import SUMMARY_JSON, TRACK_CSV, TRACK_GEOJSON, TRACK_GPX, TRACK_PARQUET, TRACK_TABLE, check_written
from ..tiles.maps import lonlat_wkt
from .index import open_index, output_beside
from .run import _Gallery, _model

log = get_logger("track")
FLOW_SIDE = 480  # pixels of the longer side the flow runs at
MIN_FLOW = 20  # tracked corners a homography needs
MAP_SIGMA = 2.0  # metres: a map fix's error, about (benchmarks/bench_track.py measures the track's)
ACCEL_SIGMA = 1.5  # m/s^1.5: the spectral density of the acceleration noise (a drone's changes of velocity)
GATE = 4.0  # sigmas: a map fix farther from the prediction is refused (unless the filter is lost)
LOST = 50.0  # metres of uncertainty past which any map fix is taken
RETRIEVAL_K = 20  # tiles matched when nothing predicts where the frame is (the first keyframe), as locate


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
    kf_step: int | None = None  # the filter's step that holds this frame
    h: np.ndarray | None = None  # the flow's homography from this frame's pixels to the previous frame's
    back: int = 0  # frames this one was carried back from the first fix (0: not carried back)
    offset: np.ndarray | None = None  # a re-anchoring's: how far the track before this fix was off


class Kalman:
    """Constant velocity in the plane: state (x, y, vx, vy); flow steps measure the velocity, map fixes the
    position; every step kept for the backwards (RTS) smoothing."""

    def __init__(self):
        self.x: np.ndarray | None = None
        self.p = np.diag([1e6, 1e6, 100.0, 100.0])
        self.steps: list[tuple] = []  # (F, predicted x, predicted P, filtered x, filtered P)
        self.starts = [0]  # the first step of each segment (a re-anchoring starts one)

    def predict(self, dt: float) -> None:
        """Move the state ``dt`` seconds on (a new step)."""
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        # continuous white-noise acceleration, discretised (Bar-Shalom): full rank, so every step is smoothable
        q = ACCEL_SIGMA ** 2 * np.array([[dt ** 3 / 3, 0, dt ** 2 / 2, 0], [0, dt ** 3 / 3, 0, dt ** 2 / 2],
                                          [dt ** 2 / 2, 0, dt, 0], [0, dt ** 2 / 2, 0, dt]])
        xp = f @ self.x
        pp = f @ self.p @ f.T + q
        self.steps.append([f, xp, pp, None, None])
        self.x, self.p = xp, pp

    def update(self, z: np.ndarray, rows: slice, sigma: float) -> None:
        """Fuse a measurement into the state.

        Args:
            z: the measured pair.
            rows: which of the state it measures: slice(0, 2) the position, slice(2, 4) the velocity.
            sigma: its standard deviation (each of the pair).
        """
        h = np.zeros((2, 4))
        h[0, rows.start], h[1, rows.start + 1] = 1.0, 1.0
        s = h @ self.p @ h.T + sigma ** 2 * np.eye(2)
        k = self.p @ h.T @ np.linalg.inv(s)
        self.x = self.x + k @ (z - h @ self.x)
        self.p = (np.eye(4) - k @ h) @ self.p

    def gate(self, z: np.ndarray, sigma: float) -> float:
        """The Mahalanobis distance of a position ``z`` from the prediction."""
        s = self.p[:2, :2] + sigma ** 2 * np.eye(2)
        d = z - self.x[:2]
        return float(math.sqrt(d @ np.linalg.solve(s, d)))

    def close(self) -> None:
        """Record the filtered state of the current step."""
        self.steps[-1][3], self.steps[-1][4] = self.x.copy(), self.p.copy()

    def restart(self, xy: np.ndarray) -> None:
        """Start a new segment at the current step from a position (a re-anchoring): the velocity is kept, the
        smoothing does not cross the boundary."""
        self.x = np.array([xy[0], xy[1], self.x[2], self.x[3]])
        self.p = np.diag([MAP_SIGMA ** 2, MAP_SIGMA ** 2, self.p[2, 2], self.p[3, 3]])
        self.starts.append(len(self.steps) - 1)

    def smoothed(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(state, covariance) of every step, smoothed backwards (Rauch-Tung-Striebel) within each segment."""
        out: list = [None] * len(self.steps)
        ends = self.starts[1:] + [len(self.steps)]
        for start, end in zip(self.starts, ends):
            out[end - 1] = (self.steps[end - 1][3], self.steps[end - 1][4])
            for i in range(end - 2, start - 1, -1):
                _, _, _, xf, pf = self.steps[i]
                f, xp, pp = self.steps[i + 1][:3]
                c = pf @ f.T @ np.linalg.inv(pp)
                xs, ps = out[i + 1]
                out[i] = (xf + c @ (xs - xp), pf + c @ (ps - pp) @ c.T)
        return out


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


def _track(index_path, source, out, opts, srt, model, checkpoint, poses) -> dict:
    t0 = time.perf_counter()
    index = open_index(index_path)
    gallery = _Gallery(index)
    frames_in = _folder_frames(source, poses, opts) if source.is_dir() else _video_frames(source, srt, opts)
    det = Detector(opts.match)
    cache = FeatureCache(det)
    keys = out / "keyframes"
    keys.mkdir(parents=True, exist_ok=True)
    tracker = _Tracker(gallery, index, det, cache, opts, keys, lambda: _model(index, model, checkpoint))
    bar = tqdm(total=frames_in.count, desc="tracking", unit="frame", disable=not progress_enabled(), leave=False)
    frames: list[Frame] = []
    try:
        for k, when, cam, image in frames_in:
            frames.append(tracker.step(Frame(k, float(when), cam), image))
            bar.update()
    finally:
        frames_in.close()
        bar.close()
    _backfill(frames)
    rows = _rows(frames, tracker.kf, opts, tracker.shifts)
    seconds = time.perf_counter() - t0
    summary = _summary(index, source, frames_in.telemetry, rows, opts, seconds, frames_in.duration)
    summary.update(keyframes=tracker.keyframes, seconds_flow=tracker.seconds["flow"], seconds_map=tracker.seconds["map"],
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
    cap, info = open_video(video)
    idx = chosen_frames(info, every=1.0 / opts.fps)
    values = {}
    if srt is not None:
        values, _ = interpolate(read_srt(srt).usable(), idx / info.fps)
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
    """The frame-to-frame state: the previous frame's grey image and corners, its image-to-ground map, the
    chain's drift, the Kalman filter, the keyframe schedule."""

    def __init__(self, gallery: _Gallery, index, det, cache, opts: TrackOptions, keys: Path, model):
        self.gallery, self.index, self.det, self.cache, self.opts, self.keys = gallery, index, det, cache, opts, keys
        self.model, self._model = None, model
        self.kf = Kalman()
        self.prev = None  # the previous frame, grey, at the flow's scale
        self.g = None
        self.drift = 0.0
        self.last_key = -math.inf
        self.last_time = None
        self.prior = None
        self._prev_raw = None  # the previous frame's point under the camera, from its map
        self.seconds = {"flow": 0.0, "map": 0.0}
        self.pending = None  # (time, offset from the track, inliers) of the last keyframe's refused fix
        self.confirmed = opts.start is not None  # two fixes by retrieval agree (or the user gave the start)
        self.fix_inliers: list[int] = []  # of the accepted map fixes
        self.shifts: list[tuple] = []  # (first step, end step, offset): segments moved by a re-anchoring
        self.keyframes = 0
        if opts.start is not None:
            wkt = next(iter(gallery.crs.values()))
            x, y = lonlat_to_dataset(np.array([opts.start[1]]), np.array([opts.start[0]]), wkt, "--start")
            self.prior = np.array([x[0], y[0]])

    def step(self, fr: Frame, image: np.ndarray) -> Frame:
        """Place one frame: flow from the previous one, a map fix when one is due, the filter."""
        import cv2

        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        scale = min(1.0, FLOW_SIDE / max(grey.shape))
        small = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else grey
        dt = 0.0 if self.last_time is None else fr.time - self.last_time
        t0 = time.perf_counter()
        if self.prev is not None:
            h = fr.h = _flow(self.prev, small, scale)
            if h is not None and self.g is not None:
                g = self.g @ h
                moved, before = _under(g, fr.camera), _under(self.g, fr.camera)
                if moved is not None:
                    self.drift += 0.02 * (0.0 if before is None else float(np.hypot(*(moved - before)))) + 0.05
                    fr.g, fr.source, fr.raw = g, "flow", moved
        self.seconds["flow"] += time.perf_counter() - t0
        if self.kf.x is not None:
            self.kf.predict(max(dt, 1e-3))
        since = fr.time - self.last_key
        need_key = (since >= self.opts.key_every - 1e-6 or self.drift > self.opts.drift_bound
                    or (fr.g is None and since >= self.opts.key_every / 4 - 1e-6))  # lost: try again soon
        if need_key:
            t0 = time.perf_counter()
            self._key(fr, image)
            self.seconds["map"] += time.perf_counter() - t0
            self.keyframes += 1
        self._filter(fr, dt)
        self.prev, self.last_time = small, fr.time
        if fr.g is not None:
            self.g = fr.g
        elif self.g is not None and self.kf.x is not None:  # no flow, no fix: the chain moves as the filter predicts
            shift = np.eye(3)
            shift[:2, 2] = self.kf.x[2:] * dt
            self.g = shift @ self.g
        return fr

    def _key(self, fr: Frame, image: np.ndarray) -> None:
        import cv2

        path = self.keys / f"{fr.index:06d}.jpg"
        cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, 92])
        rows = self._candidates(fr, path, retrieval=not self.confirmed and self.prior is None)
        cam = fr.camera if np.isfinite(fr.camera.yaw) else QueryCamera(**{**asdict(fr.camera), "yaw": 0.0})
        cands = [Candidate(r + 1, self.gallery.paths[g], tuple(float(v) for v in self.gallery.bounds[g]))
                 for r, g in enumerate(rows)]
        res = localize_one(QueryJob(0, str(path), cam, cands), self.det, self.cache, "camera")
        self.last_key = fr.time
        if not res.localized:
            fr.reason = res.reason
            return
        xy = np.array(res.xy)
        lost = self.kf.x is None or math.sqrt(max(np.linalg.eigvalsh(self.kf.p[:2, :2]))) > LOST
        if not self.confirmed and self.kf.x is not None:  # a second fix found by retrieval alone: the same place?
            offset = xy - (fr.raw if fr.raw is not None else self.kf.x[:2])
            if float(np.hypot(*offset)) < 3.0 + 0.05 * float(np.hypot(*(xy - self.kf.x[:2]))):
                self.confirmed = True
            else:  # not the place the first fix said: start again from this one (and move the track before)
                fr.offset = offset
                fr.reason = (f"the first fixes disagree by {float(np.hypot(*offset)):.0f} m: the track starts again "
                             "from this one, confirmed when the next keyframe agrees")
            lost = True
        if not lost and (sigmas := self.kf.gate(xy, MAP_SIGMA)) > GATE:
            offset = xy - (fr.raw if fr.raw is not None else self.kf.x[:2])
            if not self._agrees(fr, offset, res.inliers):
                self.pending = (fr.time, offset, res.inliers)
                fr.reason = f"map fix {sigmas:.1f} sigma from the prediction: refused"
                return
            fr.offset = offset  # two fixes in a row agree with each other, not with the track: the track was off
            fr.reason = (f"re-anchored: this fix and the previous keyframe's agree, {float(np.hypot(*offset)):.0f} m "
                         "from the track; the track before was moved by as much")
        self.pending = None
        self.fix_inliers.append(res.inliers)
        fr.fix, fr.inliers, fr.source, fr.raw = xy, res.inliers, "map", xy
        fr.g = np.asarray(res.image_to_ground, np.float64).reshape(3, 3)
        self.drift = 0.0

    def _agrees(self, fr: Frame, offset: np.ndarray, inliers: int) -> bool:
        """Whether a refused fix confirms the previous keyframe's refused fix: both off the track by the same
        offset (within 3 m and 5%), within three keyframe intervals, each at least as strong as the median fix
        the track was built on."""
        if self.pending is None:
            return False
        when, before, strength = self.pending
        floor = float(np.median(self.fix_inliers)) if self.fix_inliers else 0.0
        return (fr.time - when <= 3 * self.opts.key_every + 1e-6 and min(inliers, strength) >= floor
                and float(np.hypot(*(offset - before))) < 3.0 + 0.05 * float(np.hypot(*offset)))

    def _candidates(self, fr: Frame, path: Path, retrieval: bool = False) -> np.ndarray:
        """Tile rows to match: around the predicted footprint, or the index's retrieval with no prediction (or
        until two fixes confirm where the flight is: a repetitive map can mislead the first)."""
        centre = None
        if retrieval:
            pass
        elif fr.g is not None:
            centre = apply(fr.g, np.array([[fr.camera.width / 2, fr.camera.height / 2]]))[0][0]
        elif self.kf.x is not None:
            centre = self.kf.x[:2]
        elif self.prior is not None:
            centre = self.prior
        if centre is None or not np.isfinite(centre).all():
            if self.model is None:
                self.model = self._model()
            from ..encode.embed import embed

            emb = embed(self.model, [path], "drone", batch_size=1, device=self.opts.device)
            subset = None if self.opts.near is None else self.gallery.near_lonlat(*self.opts.near, self.opts.radius)
            if subset is not None and not len(subset):
                raise UsageError(f"--near {self.opts.near[0]},{self.opts.near[1]} --radius {self.opts.radius:g}: no "
                                 "tile of the index lies there")
            return self.index.search(emb, max(self.opts.top_k, RETRIEVAL_K), subset)[1][0]
        side = math.sqrt(fr.camera.footprint_area) if np.isfinite(fr.camera.footprint_area) else 100.0
        extent = self.gallery.bounds[:, 2] - self.gallery.bounds[:, 0]
        dist = np.hypot(*(self.gallery.xy - centre).T)
        score = dist / extent + np.abs(np.log2(extent / side))
        score[dist > extent] = np.inf  # the tile must hold the centre (or nearly)
        order = np.argsort(score, kind="stable")[: self.opts.top_k]
        return order[np.isfinite(score[order])]

    def _filter(self, fr: Frame, dt: float) -> None:
        kf = self.kf
        if kf.x is None:
            if fr.raw is None:
                return
            kf.x = np.array([fr.raw[0], fr.raw[1], 0.0, 0.0])
            kf.p = np.diag([MAP_SIGMA ** 2, MAP_SIGMA ** 2, 100.0, 100.0])
            kf.steps.append([np.eye(4), kf.x.copy(), kf.p.copy(), None, None])
        elif fr.source == "map" and fr.offset is not None:
            self.shifts.append((kf.starts[-1], len(kf.steps) - 1, fr.offset))  # the segment so far, moved
            kf.restart(fr.fix)
        elif fr.source == "map":
            kf.update(fr.fix, slice(0, 2), MAP_SIGMA)
        elif fr.source == "flow" and dt > 0 and self._prev_raw is not None:
            v = (fr.raw - self._prev_raw) / dt
            kf.update(v, slice(2, 4), (0.02 * float(np.hypot(*(fr.raw - self._prev_raw))) + 0.05) / dt)
        kf.close()
        fr.kf_step = len(kf.steps) - 1
        self._prev_raw = fr.raw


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
    """Frames before the first map fix, carried back from it by their flow (the filter starts at the fix)."""
    first = next((i for i, f in enumerate(frames) if f.kf_step is not None), None)
    if first is None:
        return
    g = frames[first].g
    for i in range(first - 1, -1, -1):
        h = frames[i + 1].h
        if g is None or h is None:
            return
        g = g @ np.linalg.inv(h)
        frames[i].g, frames[i].source, frames[i].back = g, "flow", first - i


def _rows(frames: list[Frame], kf: Kalman, opts: TrackOptions, shifts: list[tuple]) -> list[dict]:
    """One output row per frame: the smoothed position (moved where a re-anchoring found its segment off), its
    uncertainty, the source and a jump flag."""
    smooth = kf.smoothed() if kf.steps else []

    def moved(step: int) -> np.ndarray:  # frames carried back before the first step belong to the first segment
        return sum((off for start, end, off in shifts if start <= max(step, 0) < end), np.zeros(2))

    rows, last = [], None
    for fr in frames:
        step = fr.kf_step
        if step is None and fr.back and (under := _under(fr.g, fr.camera)) is not None:
            under = under + moved(-1)
            first = smooth[0][1] if smooth else np.eye(4)
            sigma = float(math.sqrt(max(np.linalg.eigvalsh(first[:2, :2])))) + 0.1 * fr.back
            att = attitude_from(fr.g, fr.camera)
            rows.append({"frame": fr.index, "time_s": fr.time, "x": float(under[0]), "y": float(under[1]),
                         "heading_deg": None if att is None else att.heading, "source": "flow",
                         "uncertainty_m": sigma, "inliers": 0, "jump": False, "reason": fr.reason})
            continue
        if step is None:
            rows.append({"frame": fr.index, "time_s": fr.time, "x": None, "y": None, "heading_deg": None,
                         "source": "none", "uncertainty_m": None, "inliers": fr.inliers, "jump": False,
                         "reason": fr.reason or "nothing placed this frame yet"})
            continue
        x, p = smooth[step]
        x = np.concatenate([x[:2] + moved(step), x[2:]])
        sigma = float(math.sqrt(max(np.linalg.eigvalsh(p[:2, :2]))))
        att = attitude_from(fr.g, fr.camera) if fr.g is not None else None
        heading = att.heading if att is not None else (float(math.degrees(math.atan2(x[2], x[3]))) % 360.0)
        jump = last is not None and math.hypot(x[0] - last[1][0], x[1] - last[1][1]) > opts.max_speed * max(
            fr.time - last[0], 1e-3) + 3 * sigma
        rows.append({"frame": fr.index, "time_s": fr.time, "x": float(x[0]), "y": float(x[1]), "heading_deg": heading,
                     "source": fr.source, "uncertainty_m": sigma, "inliers": fr.inliers, "jump": bool(jump),
                     "reason": fr.reason})
        last = (fr.time, x)
    return rows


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
