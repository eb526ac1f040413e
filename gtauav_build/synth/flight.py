"""`gtauav synth flight`: a drone video of a smooth flight over a mosaic, its DJI telemetry and its truth.

The path is a closed curve (a figure of eight inside the mosaic, ``curve``) or survey lines
joined by half-circle turns (``lines``), flown at a constant ground speed; the heading follows
the path; the gimbal tilts ``tilt`` degrees from nadir towards the heading (pitch -90 + tilt).
Each frame is rendered from the mosaic at the video's rate and written with OpenCV (MP4, mp4v):
on flat ground, ``alt`` metres up; or, with a surface (``dsm`` and/or ``dem``, as `gtauav render`
takes them), by the same ray caster as `render`: each pixel's ray meets the DSM (walls, roofs
that lean away from the image centre, trees), lit by one sun for the whole flight with cast
shadows. On a surface the drone flies as a manual DJI flight does, at a constant height: ``alt``
metres above its take-off point (the ground of the DEM, else the DSM, under the first frame),
so its height above the ground under it changes with the terrain; a frame whose camera would be
less than MIN_CLEARANCE metres above the surface refuses the flight. Beside it:

- VIDEO-STEM.SRT: one subtitle per frame in the bracketed format of DJI's Mavic 3 Enterprise
  (interop/srt.py), latitude and longitude to 6 decimals and heights to 3 as the drone writes
  them, the 35 mm equivalent focal length of the frame's field of view, and the gimbal's yaw,
  pitch and roll;
- VIDEO-STEM.truth.csv: frame, time_s, x, y (the mosaic's CRS), lat, lon, alt, roll, pitch, yaw,
  hfov of every frame, unrounded; on a surface also cam_z (the camera's height in the DEM's datum) and
  agl (its height above the ground under it).
"""

from __future__ import annotations

import math
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pyarrow as pa
from pyarrow import csv
from tqdm import tqdm

from ..cores import default_workers
from ..errors import InputError, UsageError
from ..geo.camera import intrinsics_from_fov
from ..geo.crs import dataset_to_lonlat
from ..log import progress_enabled
from ..tables.atomic import atomic_path, refuse_outputs
from ..tiles.source import open_mosaic
from .render import Texture, render_view
from .render_run import ViewSource
from .style import apply_style
from .sunlight import parse_sun, view_sun

DIAGONAL_35MM = math.hypot(36.0, 24.0)
MIN_CLEARANCE = 10.0  # metres: a camera closer to the surface than this would fly into it
START = datetime(2026, 6, 21, 10, 0, 0)  # the flight's clock: a fixed date, so files are reproducible


MIN_SIDE, MAX_SIDE = 16, 8192  # pixels a side of a frame the MP4 writer takes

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
    dsm: Path | None = None  # the surface each ray meets (terrain, roofs, trees)
    dem: Path | None = None  # the ground the take-off height is measured on (without it: the DSM)
    sun: str | None = None  # with a surface: "AZ,EL", "random" (one draw from ``seed``, the default) or "none"
    workers: int | None = None  # threads drawing frames (default: one per core, at most 8)
    area: tuple[float, float, float, float] | None = None  # (minx, miny, maxx, maxy): where the path stays

    def validate(self) -> None:
        """Refuse values that cannot make a flight, naming the option."""
        if not (self.seconds > 0 and self.fps > 0 and self.speed > 0 and self.alt > 0):
            raise UsageError("--seconds, --fps, --speed and --alt must be positive")
        frames = int(round(self.seconds * self.fps))
        if frames < 2:  # a 0- or 1-frame MP4 is one OpenCV cannot open again, its SRT and truth empty
            raise UsageError(f"--seconds {self.seconds:g} at --fps {self.fps:g} makes {frames} frame(s); a flight needs "
                             f"at least 2: give --seconds {2 / self.fps:g} or more")
        if not all(MIN_SIDE <= v <= MAX_SIDE for v in self.size):
            raise UsageError(f"--size {self.size[0]}x{self.size[1]}: each side must lie within {MIN_SIDE}-{MAX_SIDE} "
                             "pixels (an MP4 frame)")
        if not 0 <= self.tilt <= 60:
            raise UsageError(f"--tilt {self.tilt}: give 0 (nadir) to 60 degrees")
        if self.path not in ("curve", "lines"):
            raise UsageError(f"--path {self.path!r}: choose curve or lines")
        if self.area is not None and not (self.area[0] < self.area[2] and self.area[1] < self.area[3]):
            raise UsageError(f"--area {' '.join(f'{v:g}' for v in self.area)}: give MINX MINY MAXX MAXY, min < max")
        if self.sun is not None and self.dsm is None and self.dem is None:
            raise UsageError(f"--sun {self.sun}: needs --dsm or --dem (flat ground is lit alike everywhere)")

    def flight_sun(self):
        """The one sun of the whole flight (a Sun, or None: unlit), drawn once from the seed for "random"."""
        if self.dsm is None and self.dem is None:
            return None
        return view_sun(parse_sun("random" if self.sun is None else self.sun), self.seed, 0)


def flight_path(plan: FlightPlan, bounds: tuple, ground_width: float) -> dict[str, np.ndarray]:
    """Where the drone is at every frame.

    Args:
        plan: the FlightPlan (path kind, speed, duration, rate, and the area it stays in).
        bounds: the mosaic's (minx, miny, maxx, maxy), metres.
        ground_width: a view's width on the ground: the margin kept from the mosaic's edges.

    Returns:
        {"x", "y", "yaw"}: arrays of one value per frame (yaw along the path, 0 north, 90 east).
    """
    minx, miny, maxx, maxy = bounds
    margin = ground_width
    minx, miny, maxx, maxy = minx + margin, miny + margin, maxx - margin, maxy - margin
    if plan.area is not None:  # the path's box: the area, kept a view's width inside the mosaic
        a = plan.area
        minx, miny, maxx, maxy = max(minx, a[0]), max(miny, a[1]), min(maxx, a[2]), min(maxy, a[3])
    cx, cy, ax, ay = (minx + maxx) / 2, (miny + maxy) / 2, (maxx - minx) / 2, (maxy - miny) / 2
    if ax <= 0 or ay <= 0:
        where = "the mosaic" if plan.area is None else f"--area {' '.join(f'{v:g}' for v in plan.area)} in the mosaic"
        raise InputError(f"{where} ({(bounds[2] - bounds[0]):.0f} x {(bounds[3] - bounds[1]):.0f} m) leaves no room "
                         f"for a flight whose view is {ground_width:.0f} m wide ({margin:.0f} m kept from the "
                         "mosaic's edges); fly lower (--alt), widen --area or give a larger mosaic")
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


def _outputs(out: Path, mosaic: Path, plan: FlightPlan, overwrite: bool) -> tuple[Path, Path, Path]:
    """The video, its SRT and its truth table, or the one-line refusal (not .mp4, an input, a device, there)."""
    if out.suffix.lower() != ".mp4":
        raise UsageError(f"--out {out}: the video is written as MP4; give a name ending in .mp4")
    srt, truth = out.with_suffix(".SRT"), out.with_name(out.stem + ".truth.csv")
    refuse_outputs((out, srt, truth), (mosaic, plan.dsm, plan.dem), overwrite)
    return out, srt, truth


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
    out, srt, truth = _outputs(Path(out), mosaic, plan, overwrite)
    w, h = plan.size
    sun = plan.flight_sun()
    with open_mosaic(mosaic) as m:
        if m.crs_wkt is None:
            raise InputError(f"{mosaic}: no CRS; an SRT needs latitudes and longitudes")
        bounds, crs = m.bounds, m.crs_wkt
        # as render draws a view: rays meet the DSM (else the DEM), heights are measured on the DEM (else the DSM);
        # a raster that is refused is refused here, before anything is written
        source = replace(ViewSource.of(mosaic, plan.dem, crs, plan.dsm), bounds=tuple(bounds))
        surface, ground = source.terrain(), source.ground()
        source.release()  # held by this flight only, not by the process's cache
        tex = Texture.from_mosaic(m)
    ground_width = 2 * plan.alt * math.tan(math.radians(plan.hfov) / 2) / math.cos(math.radians(plan.tilt))
    path = flight_path(plan, bounds, ground_width)
    hfov_v = math.degrees(2 * math.atan(math.tan(math.radians(plan.hfov) / 2) * h / w))
    fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(plan.hfov, hfov_v, w, h))
    pitch = -90.0 + plan.tilt
    lon, lat = dataset_to_lonlat(path["x"], path["y"], crs)
    n = len(path["x"])
    heights = _camera_heights(path, plan, surface, ground)
    poses = [dict(image=f"frame {k}", x=path["x"][k], y=path["y"][k], alt=plan.alt, roll=0.0, pitch=pitch,
                  yaw=path["yaw"][k], fx=fx, fy=fy, cx=cx, cy=cy, **({} if heights is None else
                                                                       {"cam_z": float(heights["cam_z"][k])}))
             for k in range(n)]

    def draw(k: int) -> np.ndarray:
        rgb = apply_style(render_view(tex, poses[k], w, h, surface, sun), plan.style, plan.seed * 100003 + k)
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)

    bar = tqdm(total=n, desc="flight", unit="frame", disable=not progress_enabled(), leave=False)
    with atomic_path(out) as tmp_video:
        writer = cv2.VideoWriter(str(tmp_video), cv2.VideoWriter_fourcc(*"mp4v"), plan.fps, (w, h))
        if not writer.isOpened():
            raise InputError(f"{out}: OpenCV cannot write an MP4 video here (no mp4v encoder)")
        try:
            for frame in _in_order(draw, n, plan.workers):
                writer.write(frame)
                bar.update()
        finally:
            writer.release()
            bar.close()
    focal = DIAGONAL_35MM * w / math.hypot(w, h) / (2 * math.tan(math.radians(plan.hfov) / 2))
    above_sea = np.full(n, plan.alt + 312.0) if heights is None else heights["cam_z"]  # flat: a made-up take-off
    with atomic_path(srt) as tmp:
        tmp.write_text("".join(_subtitle(k, plan.fps, lat[k], lon[k], plan.alt, above_sea[k], path["yaw"][k], pitch,
                                         focal) for k in range(n)), encoding="utf-8")
    cols = {"frame": np.arange(n), "time_s": np.arange(n) / plan.fps, "x": path["x"], "y": path["y"], "lat": lat,
            "lon": lon, "alt": np.full(n, plan.alt), "roll": np.zeros(n), "pitch": np.full(n, pitch),
            "yaw": path["yaw"], "hfov": np.full(n, plan.hfov), **(heights or {})}
    with atomic_path(truth) as tmp:
        csv.write_csv(pa.table(cols), tmp)
    return {"video": out, "srt": srt, "truth": truth, "frames": n}


def _camera_heights(path: dict, plan: FlightPlan, surface, ground) -> dict[str, np.ndarray] | None:
    """On a surface, each frame's camera height in the DEM's datum (the take-off ground under the first frame plus
    ``plan.alt``, constant) and its height above the ground under it; None on flat ground.

    Raises:
        InputError: the take-off point has no height, or a frame's camera is less than MIN_CLEARANCE metres above
            the surface under it (the frame and the heights named).
    """
    if surface is None:
        return None
    takeoff = float(ground.height(path["x"][:1], path["y"][:1])[0])
    if not math.isfinite(takeoff):
        raise InputError(f"{plan.dem or plan.dsm}: no height at the take-off point ({path['x'][0]:.1f}, "
                         f"{path['y'][0]:.1f}); give a surface without holes there")
    cam_z = np.full(len(path["x"]), takeoff + plan.alt)
    top = surface.height(path["x"], path["y"])
    low = np.flatnonzero(~(cam_z - top >= MIN_CLEARANCE))
    if len(low):
        k = int(low[0])
        raise InputError(f"frame {k}: the camera at {cam_z[k]:.1f} m would be {cam_z[k] - top[k]:.1f} m above the "
                         f"surface under it ({top[k]:.1f} m; NaN: a hole in the surface); fly higher (--alt, metres "
                         "above the take-off point)")
    return {"cam_z": cam_z, "agl": cam_z - ground.height(path["x"], path["y"])}


def _in_order(draw, n: int, workers: int | None):
    """draw(0) .. draw(n - 1) on a pool of threads (the renderer's kernels free the GIL), yielded in order with a
    bounded number of frames ahead."""
    threads = workers or default_workers()
    if threads <= 1:
        yield from (draw(k) for k in range(n))
        return
    with ThreadPoolExecutor(threads) as pool:
        ahead: deque = deque()
        for k in range(n):
            ahead.append(pool.submit(draw, k))
            if len(ahead) > 2 * threads:
                yield ahead.popleft().result()
        while ahead:
            yield ahead.popleft().result()


def _timecode(t: float) -> str:
    ms = int(round(t * 1000))
    return f"{ms // 3600000:02d}:{ms // 60000 % 60:02d}:{ms // 1000 % 60:02d},{ms % 1000:03d}"


def _subtitle(k: int, fps: float, lat: float, lon: float, alt: float, abs_alt: float, yaw: float, pitch: float,
              focal: float) -> str:
    """Subtitle k as a Mavic 3 Enterprise writes it (CRLF line ends, as DJI's files have)."""
    t0, t1 = k / fps, (k + 1) / fps
    when = (START + timedelta(seconds=t0)).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
    yaw = -((-yaw + 180.0) % 360.0 - 180.0)
    lines = [str(k + 1), f"{_timecode(t0)} --> {_timecode(t1)}",
             f'<font size="28">FrameCnt: {k + 1}, DiffTime: {int(round(1000 / fps))}ms',
             when,
             f"[iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [color_md: default] [focal_len: {focal:.2f}] "
             f"[dzoom: 1.00] [latitude: {lat:.6f}] [longitude: {lon:.6f}] [rel_alt: {alt:.3f} abs_alt: "
             f"{abs_alt:.3f}] [gb_yaw: {yaw:.1f} gb_pitch: {pitch:.1f} gb_roll: 0.0] [ct: 5500] </font>"]
    return "\r\n".join(lines) + "\r\n\r\n"
