"""`gtauav synth flight`: a drone video of a smooth flight over a mosaic, its DJI telemetry and its truth.

The path is a closed curve (a figure of eight inside the mosaic, ``curve``) or survey lines
joined by half-circle turns (``lines``), flown at a constant ground speed; the heading follows
the path; the gimbal tilts ``tilt`` degrees from nadir towards the heading (pitch -90 + tilt).
Each frame is rendered from the mosaic (flat ground) at the video's rate and written with
OpenCV (MP4, mp4v). Beside it:

- VIDEO-STEM.SRT: one subtitle per frame in the bracketed format of DJI's Mavic 3 Enterprise
  (interop/srt.py), latitude and longitude to 6 decimals and heights to 3 as the drone writes
  them, the 35 mm equivalent focal length of the frame's field of view, and the gimbal's yaw,
  pitch and roll;
- VIDEO-STEM.truth.csv: frame, time_s, x, y (the mosaic's CRS), lat, lon, alt, roll, pitch, yaw,
  hfov of every frame, unrounded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pyarrow as pa
from pyarrow import csv
from tqdm import tqdm

from ..errors import InputError, UsageError
from ..geo.camera import intrinsics_from_fov
from ..geo.crs import dataset_to_lonlat
from ..log import progress_enabled
from ..tables.atomic import atomic_path, refuse_existing
from ..tiles.source import open_mosaic
from .render import Texture, render_view
from .style import apply_style

DIAGONAL_35MM = math.hypot(36.0, 24.0)
START = datetime(2026, 6, 21, 10, 0, 0)  # the flight's clock: a fixed date, so files are reproducible


@dataclass
class FlightPlan:
    """What `synth flight` flies."""

    seconds: float = 120.0
    fps: float = 30.0
    size: tuple[int, int] = (640, 360)
    alt: float = 120.0  # metres above the (flat) ground, the take-off point's height
    speed: float = 8.0  # m/s over the ground
    tilt: float = 20.0  # degrees from nadir towards the heading
    hfov: float = 70.0
    path: str = "curve"
    style: str = "mild"
    seed: int = 0

    def validate(self) -> None:
        """Refuse values that cannot make a flight, naming the option."""
        if not (self.seconds > 0 and self.fps > 0 and self.speed > 0 and self.alt > 0):
            raise UsageError("--seconds, --fps, --speed and --alt must be positive")
        if not 0 <= self.tilt <= 60:
            raise UsageError(f"--tilt {self.tilt}: give 0 (nadir) to 60 degrees")
        if self.path not in ("curve", "lines"):
            raise UsageError(f"--path {self.path!r}: choose curve or lines")


def flight_path(plan: FlightPlan, bounds: tuple, ground_width: float) -> dict[str, np.ndarray]:
    """Where the drone is at every frame.

    Args:
        plan: the FlightPlan (path kind, speed, duration, rate).
        bounds: the mosaic's (minx, miny, maxx, maxy), metres.
        ground_width: a view's width on the ground: the margin kept from the edges.

    Returns:
        {"x", "y", "yaw"}: arrays of one value per frame (yaw along the path, 0 north, 90 east).
    """
    minx, miny, maxx, maxy = bounds
    margin = ground_width
    cx, cy, ax, ay = (minx + maxx) / 2, (miny + maxy) / 2, (maxx - minx) / 2 - margin, (maxy - miny) / 2 - margin
    if ax <= 0 or ay <= 0:
        raise InputError(f"the mosaic ({maxx - minx:.0f} x {maxy - miny:.0f} m) is too small for a flight whose "
                         f"view is {ground_width:.0f} m wide; fly lower (--alt) or give a larger mosaic")
    s = np.linspace(0, 1, 20001)
    if plan.path == "curve":  # a figure of eight
        px, py = cx + ax * np.sin(2 * np.pi * s), cy + ay * np.sin(4 * np.pi * s) / 2
    else:  # survey lines north-south, joined by half circles
        px, py = _lines(s, cx, cy, ax, ay, spacing=0.8 * ground_width)
    along = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))])
    n = int(round(plan.seconds * plan.fps))
    d = (np.arange(n) / plan.fps * plan.speed) % along[-1]
    x, y = np.interp(d, along, px), np.interp(d, along, py)
    ahead = (d + 0.5) % along[-1]
    yaw = np.degrees(np.arctan2(np.interp(ahead, along, px) - x, np.interp(ahead, along, py) - y))
    return {"x": x, "y": y, "yaw": yaw}


def _lines(s, cx, cy, ax, ay, spacing):
    """A lawnmower path over [cx - ax, cx + ax] x [cy - ay, cy + ay], parametrised by s in [0, 1]."""
    k = max(2, int(2 * ax / spacing) + 1)
    xs = np.linspace(cx - ax, cx + ax, k)
    pts = []
    for i, x in enumerate(xs):
        y0, y1 = (cy - ay, cy + ay) if i % 2 == 0 else (cy + ay, cy - ay)
        pts += [(x, y0), (x, y1)]
    pts = np.array(pts)
    seg = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    return np.interp(s * seg[-1], seg, pts[:, 0]), np.interp(s * seg[-1], seg, pts[:, 1])


def synth_flight(mosaic: Path, out: Path, plan: FlightPlan, overwrite: bool = False) -> dict:
    """`gtauav synth flight`: the video, its .SRT and its truth table (module docstring).

    Args:
        mosaic: a georeferenced mosaic (a CRS is needed for the SRT's latitudes).
        out: the video (.mp4).
        plan: the FlightPlan.
        overwrite: replace existing outputs.

    Returns:
        The three paths and the frame count.
    """
    import cv2

    plan.validate()
    out = Path(out)
    srt, truth = out.with_suffix(".SRT"), out.with_name(out.stem + ".truth.csv")
    for p in (out, srt, truth):
        refuse_existing(p, overwrite)
    w, h = plan.size
    with open_mosaic(mosaic) as m:
        if m.crs_wkt is None:
            raise InputError(f"{mosaic}: no CRS; an SRT needs latitudes and longitudes")
        tex, bounds, crs = Texture.from_mosaic(m), m.bounds, m.crs_wkt
    ground_width = 2 * plan.alt * math.tan(math.radians(plan.hfov) / 2) / math.cos(math.radians(plan.tilt))
    path = flight_path(plan, bounds, ground_width)
    hfov_v = math.degrees(2 * math.atan(math.tan(math.radians(plan.hfov) / 2) * h / w))
    fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(plan.hfov, hfov_v, w, h))
    pitch = -90.0 + plan.tilt
    lon, lat = dataset_to_lonlat(path["x"], path["y"], crs)
    n = len(path["x"])
    writer = None
    bar = tqdm(total=n, desc="flight", unit="frame", disable=not progress_enabled(), leave=False)
    with atomic_path(out) as tmp_video:
        writer = cv2.VideoWriter(str(tmp_video), cv2.VideoWriter_fourcc(*"mp4v"), plan.fps, (w, h))
        if not writer.isOpened():
            raise InputError(f"{out}: OpenCV cannot write an MP4 video here (no mp4v encoder)")
        try:
            for k in range(n):
                pose = dict(x=path["x"][k], y=path["y"][k], alt=plan.alt, roll=0.0, pitch=pitch, yaw=path["yaw"][k],
                            fx=fx, fy=fy, cx=cx, cy=cy)
                rgb = apply_style(render_view(tex, pose, w, h), plan.style, plan.seed * 100003 + k)
                writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                bar.update()
        finally:
            writer.release()
            bar.close()
    focal = DIAGONAL_35MM * w / math.hypot(w, h) / (2 * math.tan(math.radians(plan.hfov) / 2))
    with atomic_path(srt) as tmp:
        tmp.write_text("".join(_subtitle(k, plan.fps, lat[k], lon[k], plan.alt, path["yaw"][k], pitch, focal)
                               for k in range(n)), encoding="utf-8")
    cols = {"frame": np.arange(n), "time_s": np.arange(n) / plan.fps, "x": path["x"], "y": path["y"], "lat": lat,
            "lon": lon, "alt": np.full(n, plan.alt), "roll": np.zeros(n), "pitch": np.full(n, pitch),
            "yaw": path["yaw"], "hfov": np.full(n, plan.hfov)}
    with atomic_path(truth) as tmp:
        csv.write_csv(pa.table(cols), tmp)
    return {"video": out, "srt": srt, "truth": truth, "frames": n}


def _timecode(t: float) -> str:
    ms = int(round(t * 1000))
    return f"{ms // 3600000:02d}:{ms // 60000 % 60:02d}:{ms // 1000 % 60:02d},{ms % 1000:03d}"


def _subtitle(k: int, fps: float, lat: float, lon: float, alt: float, yaw: float, pitch: float, focal: float) -> str:
    """Subtitle k as a Mavic 3 Enterprise writes it (CRLF line ends, as DJI's files have)."""
    t0, t1 = k / fps, (k + 1) / fps
    when = (START + timedelta(seconds=t0)).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
    yaw = -((-yaw + 180.0) % 360.0 - 180.0)
    lines = [str(k + 1), f"{_timecode(t0)} --> {_timecode(t1)}",
             f'<font size="28">FrameCnt: {k + 1}, DiffTime: {int(round(1000 / fps))}ms',
             when,
             f"[iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [color_md: default] [focal_len: {focal:.2f}] "
             f"[dzoom: 1.00] [latitude: {lat:.6f}] [longitude: {lon:.6f}] [rel_alt: {alt:.3f} abs_alt: "
             f"{alt + 312.0:.3f}] [gb_yaw: {yaw:.1f} gb_pitch: {pitch:.1f} gb_roll: 0.0] [ct: 5500] </font>"]
    return "\r\n".join(lines) + "\r\n\r\n"
