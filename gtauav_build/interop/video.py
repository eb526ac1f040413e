"""`gtauav poses from-video`: frames of a drone video, each with the pose its telemetry gives at its time.

Frames are decoded with OpenCV at the chosen times (``--every`` seconds, or ``--frames`` spread
evenly), frame k at k / fps seconds. The telemetry (a DJI .SRT, interop/srt.py; the one beside
the video with the same stem unless ``--srt``) is interpolated to each frame's time: linearly
in latitude, longitude, heights and angles, the angles unwrapped across +-180 first. Records
with a note (time going back, a GPS jump) are left out; a frame outside the telemetry's span
(the SRT ends before the video) is refused with its time and the span, never extrapolated.

The pose (docs/poses.md): ``alt`` is the height above the take-off point (rel_alt, or the
comma and Mavic Pro formats' H / BAROMETER) minus ``--ground-elevation``; roll, pitch, yaw
are the gimbal's where the SRT gives them, else pitch -90 and roll 0 with ``--assume-nadir``
and the yaw of the flight track. The field of view: ``--hfov``, else the SRT's 35 mm
equivalent focal length taken on the video frame's diagonal (a video mode that crops the
sensor records its own equivalent); ``hfov_source`` says which per row. A video mode's crop
that the SRT does not record needs ``--hfov``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
from pyarrow import csv
from tqdm import tqdm

from ..errors import DatasetError, InputError, UsageError
from ..log import get_logger, progress_enabled
from ..tables.atomic import atomic_path, refuse_outputs
from ..tables.images import require_regular
from .photos import link_photos, track_yaws
from .srt import Telemetry, read_srt, unwrap_degrees, wrap_degrees

log = get_logger("poses")
DIAGONAL_35MM = math.hypot(36.0, 24.0)
MAX_FRAME_PIXELS = 8192 * 4320  # 8K: past any drone's video
SRT_SUFFIXES = (".SRT", ".srt")


@dataclass
class VideoInfo:
    """What OpenCV reads of a video's header."""

    path: Path
    fps: float
    frames: int
    width: int
    height: int

    @property
    def duration(self) -> float:
        """Seconds."""
        return self.frames / self.fps


def open_video(path: Path):
    """(cv2.VideoCapture, VideoInfo) of a video file; an InputError for a file OpenCV cannot read, a frame rate
    that is not positive, no frames, or a frame size past 8K."""
    import cv2

    path = Path(path)
    require_regular(path, "video")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: OpenCV cannot open it as a video (not a video, or a codec this OpenCV lacks); "
                         "convert it, e.g. ffmpeg -i in.mov -c:v libx264 out.mp4")
    fps, n = cap.get(cv2.CAP_PROP_FPS), int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    if not (math.isfinite(fps) and fps > 0):
        cap.release()
        raise InputError(f"{path}: its frame rate is {fps:g}; frame times cannot be known (re-mux it with ffmpeg, "
                         "which writes the rate)")
    if n <= 0 or w <= 0 or h <= 0:
        cap.release()
        raise InputError(f"{path}: no frames ({n} frames of {w} x {h}); is the file complete?")
    if w * h > MAX_FRAME_PIXELS:
        cap.release()
        raise InputError(f"{path}: frames of {w} x {h}, past 8K; scale it down first")
    return cap, VideoInfo(path, float(fps), n, w, h)


def check_rate(info: VideoInfo, tel: Telemetry, srt: Path) -> None:
    """Refuse a video whose telemetry runs well past its end: its header's frame rate is then not the one it was
    shot at (a header that says 0 fps is read by OpenCV as 25), and every frame's time would be off by the ratio.
    A telemetry that ends before the video is allowed (the frames past it are refused one by one).

    Args:
        info: the video's header, as OpenCV reads it.
        tel: its telemetry.
        srt: the telemetry's file (named in the refusal).

    Raises:
        InputError: the telemetry spans more than 10% (and 1 s) past the video's duration.
    """
    t = tel.column("time_s")
    span = float(t.max() - t.min()) if len(t) else 0.0
    if span > 1.1 * info.duration + 1.0:
        raise InputError(f"{info.path}: {info.frames} frames at {info.fps:g} fps last {info.duration:.1f} s, but its "
                         f"telemetry {srt} spans {span:.1f} s: the header's frame rate is not the video's (a rate of 0 "
                         f"is read as 25); re-mux it with its rate, e.g. ffmpeg -r {info.frames / span:.3g} -i in.mp4 "
                         "-c copy out.mp4")


def chosen_frames(info: VideoInfo, every: float | None = None, count: int | None = None) -> np.ndarray:
    """The frames to take.

    Args:
        info: the video.
        every: seconds between frames, from the first; or
        count: frames spread evenly (neither: one a second).

    Returns:
        Sorted frame indices.
    """
    if every is not None and count is not None:
        raise UsageError("give --every or --frames, not both")
    if count is not None:
        if count < 1:
            raise UsageError(f"--frames {count}: give at least 1")
        return np.unique(np.round(np.linspace(0, info.frames - 1, min(count, info.frames))).astype(np.int64))
    every = 1.0 if every is None else every
    if not every > 0:
        raise UsageError(f"--every {every}: give a positive number of seconds")
    return np.unique(np.round(np.arange(0, info.duration, every) * info.fps).astype(np.int64).clip(0, info.frames - 1))


def read_frames(cap, info: VideoInfo, indices: np.ndarray):
    """Decode the frames ``indices``, in order (seeking is not exact in every container).

    Args:
        cap: the open cv2.VideoCapture.
        info: its VideoInfo.
        indices: sorted frame indices.

    Yields:
        (index, BGR frame).

    Raises:
        InputError: the video ends before the last one.
    """
    want = iter(indices.tolist())
    nxt = next(want, None)
    k = 0
    while nxt is not None:
        if k < nxt:
            if not cap.grab():
                break
            k += 1
            continue
        ok, frame = cap.read()
        if not ok:
            break
        yield k, frame
        k += 1
        nxt = next(want, None)
    if nxt is not None:
        raise InputError(f"{info.path}: ends at frame {k} ({k / info.fps:.2f} s) though its header says "
                         f"{info.frames}; frames from {nxt} on cannot be read (a cut or damaged file)")


def interpolate(tel: Telemetry, times: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The telemetry at ``times`` (seconds): ({column: values}, inside), values NaN outside the records' span or
    where a column has no value around a time; angles interpolated unwrapped, returned in (-180, 180]."""
    t = tel.column("time_s")
    inside = (times >= t[0] - 1e-6) & (times <= t[-1] + 1e-6)
    out = {}
    for name in ("lat", "lon", "rel_alt", "abs_alt", "altitude", "gimbal_pitch", "gimbal_roll", "gimbal_yaw",
                 "drone_yaw", "focal_len"):
        v = tel.column(name)
        ok = np.isfinite(v)
        angle = name.endswith(("_yaw", "_roll", "_pitch"))
        if ok.sum() < 1:
            out[name] = np.full(len(times), np.nan)
            continue
        src = unwrap_degrees(v[ok]) if angle else v[ok]
        vals = np.interp(times, t[ok], src) if ok.sum() > 1 else np.full(len(times), src[0])
        vals[(times < t[ok][0] - 1e-6) | (times > t[ok][-1] + 1e-6)] = np.nan
        out[name] = wrap_degrees(vals) if angle else vals
    return out, inside


def poses_from_video(video: Path, out: Path, srt: Path | None = None, every: float | None = None,
                     count: int | None = None, hfov: float | None = None, ground_elevation: float = 0.0,
                     assume_nadir: bool = False, images: Path | None = None, dataset: Path | None = None,
                     overwrite: bool = False) -> dict:
    """`gtauav poses from-video`: frames as drone images and their poses (module docstring).

    Args:
        video: the video file.
        out: the pose CSV (refused frames in OUT's stem + .rejects.csv).
        srt: its telemetry; default the .SRT beside it with the same stem.
        every: seconds between frames; or
        count: frames spread evenly (default one a second).
        hfov: the video's horizontal field of view, degrees (else from the SRT's focal length).
        ground_elevation: the ground's height above the take-off point, metres.
        assume_nadir: frames whose telemetry has no gimbal angles look straight down.
        images: where the frames go (default OUT's folder / VIDEO-STEM_frames).
        dataset: also make the frames this dataset's drone images (hard links where possible).
        overwrite: replace existing outputs.

    Returns:
        What was written: rows, refused, the paths.
    """
    out = Path(out)
    srt = Path(srt) if srt is not None else _srt_beside(Path(video))
    rejects = out.with_name(out.stem + ".rejects.csv")
    refuse_outputs((out, rejects), (video, srt), overwrite)
    tel = read_srt(srt).usable()
    cap, info = open_video(video)
    try:
        check_rate(info, tel, srt)
        idx = chosen_frames(info, every, count)
        values, inside = interpolate(tel, idx / info.fps)
        rows, refused = _pose_rows(info, idx, values, inside, tel, hfov, ground_elevation, assume_nadir)
        folder = Path(images) if images is not None else out.parent / f"{Path(video).stem}_frames"
        taken = [r["image"] for r in rows if (folder / r["image"]).exists()]
        if taken and not overwrite:  # DJI names repeat across cards: another video's frames may be there
            raise DatasetError(f"{folder} already holds frames this run would write ({taken[0]}, {len(taken)} in all), "
                               "perhaps of another video of the same name; pass --overwrite to replace them, or give "
                               "--images DIR")
        _write_frames(cap, info, folder, rows)
    finally:
        cap.release()
    linked = link_photos(folder, [r["image"] for r in rows], dataset, overwrite) if dataset is not None and rows else None
    rejects.unlink(missing_ok=True)  # with --overwrite: this run's rejects, or none
    if refused:
        with atomic_path(rejects) as tmp:
            csv.write_csv(pa.table({"frame": [f for f, _ in refused], "reason": [w for _, w in refused]}), tmp)
    if not rows:
        raise InputError(f"{video}: no frame got a pose ({len(refused)} refused, e.g. {refused[0][1]}); every "
                         f"reason in {rejects}")
    with atomic_path(out) as tmp:
        csv.write_csv(pa.table({k: [r[k] for r in rows] for k in rows[0]}), tmp)
    return {"out": out, "written": len(rows), "refused": refused, "rejects": rejects, "frames_folder": folder,
            "srt": srt, "linked": linked, "fps": info.fps, "duration": info.duration}


def _srt_beside(video: Path) -> Path:
    for suffix in SRT_SUFFIXES:
        if (p := video.with_suffix(suffix)).is_file():
            return p
    raise InputError(f"{video}: no telemetry beside it ({video.with_suffix('.SRT').name} not found); give --srt FILE")


def _pose_rows(info: VideoInfo, idx, v: dict, inside, tel: Telemetry, hfov, ground_elevation, assume_nadir):
    """The pose row of each chosen frame, and (frame, reason) for those that get none."""
    t = idx / info.fps
    span = f"{tel.column('time_s')[0]:.2f}-{tel.column('time_s')[-1]:.2f} s"
    height = np.where(np.isfinite(v["rel_alt"]), v["rel_alt"], v["altitude"]) - ground_elevation
    height_src = np.where(np.isfinite(v["rel_alt"]), "rel_alt (above take-off)", "altitude (taken as above take-off)")
    yaw = np.where(np.isfinite(v["gimbal_yaw"]), v["gimbal_yaw"], v["drone_yaw"])
    track = track_yaws(v["lat"], v["lon"])
    rows, refused = [], []
    for k, (frame, when) in enumerate(zip(idx.tolist(), t)):
        why = _why_not(k, when, inside, v, height, assume_nadir, hfov, span)
        if why:
            refused.append((frame, why))
            continue
        fov, fov_src = _fov(hfov, v["focal_len"][k], info)
        pitch, roll = (v["gimbal_pitch"][k], v["gimbal_roll"][k]) if np.isfinite(v["gimbal_pitch"][k]) else (-90.0, 0.0)
        heading = yaw[k] if np.isfinite(yaw[k]) else track[k]
        rows.append({"image": f"{info.path.stem}_{frame:06d}.jpg", "frame": frame, "time_s": round(float(when), 6),
                     "lat": float(v["lat"][k]), "lon": float(v["lon"][k]), "alt": float(height[k]),
                     "roll": float(roll if np.isfinite(roll) else 0.0), "pitch": float(pitch), "yaw": float(heading),
                     "hfov": fov, "vfov": math.degrees(2 * math.atan(math.tan(math.radians(fov) / 2) * info.height
                                                                     / info.width)),
                     "width": info.width, "height": info.height, "alt_source": str(height_src[k]),
                     "attitude_source": "srt gimbal" if np.isfinite(v["gimbal_pitch"][k]) else
                     ("assumed nadir, yaw " + ("srt airframe" if np.isfinite(yaw[k]) else "of the track")),
                     "hfov_source": fov_src})
    return rows, refused


def _why_not(k, when, inside, v, height, assume_nadir, hfov, span) -> str | None:
    if not inside[k] or not np.isfinite(v["lat"][k]):
        return f"{when:.2f} s is outside the telemetry ({span}): the SRT ends before the video, or begins after it"
    if not np.isfinite(height[k]):
        return f"{when:.2f} s: the telemetry gives no height above the take-off point (rel_alt, H or BAROMETER)"
    if not height[k] > 0:
        return f"{when:.2f} s: {height[k]:.1f} m above the ground is not a flight (before take-off, or --ground-elevation)"
    if not np.isfinite(v["gimbal_pitch"][k]) and not assume_nadir:
        return f"{when:.2f} s: the telemetry gives no gimbal attitude; --assume-nadir takes the camera as looking down"
    if hfov is None and not np.isfinite(v["focal_len"][k]):
        return f"{when:.2f} s: the telemetry gives no focal length; give the video's --hfov"
    return None


def _fov(hfov, focal_len, info: VideoInfo) -> tuple[float, str]:
    if hfov is not None:
        return float(hfov), "--hfov"
    width_mm = DIAGONAL_35MM * info.width / math.hypot(info.width, info.height)  # 35 mm equivalent on the diagonal
    return math.degrees(2 * math.atan(width_mm / (2 * focal_len))), f"srt focal_len {focal_len:.1f} mm (35 mm equivalent)"


def _write_frames(cap, info: VideoInfo, folder: Path, rows: list[dict]) -> None:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=len(rows), desc="frames", unit="frame", disable=not progress_enabled(), leave=False)
    by_frame = {r["frame"]: r for r in rows}
    for frame, image in read_frames(cap, info, np.array(sorted(by_frame), np.int64)):
        with atomic_path(folder / by_frame[frame]["image"]) as tmp:
            if not cv2.imwrite(str(tmp), image, [cv2.IMWRITE_JPEG_QUALITY, 95]):
                raise InputError(f"{folder}: cannot write frames there")
        bar.update()
    bar.close()
