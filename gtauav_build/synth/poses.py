"""Seeded drone poses whose footprints lie inside a mosaic (the paper's ranges by default)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from pyarrow import csv

from ..errors import UsageError
from ..geo.camera import Intrinsics, intrinsics_from_fov
from ..geo.footprint import footprints
from ..tables.atomic import atomic_path, refuse_existing


@dataclass
class PoseRanges:
    """Ranges the synthetic poses are drawn from (altitude, angles, field of view, image size)."""
    alt: tuple[float, float] = (80.0, 650.0)
    pitch: tuple[float, float] = (-100.0, -80.0)
    roll: tuple[float, float] = (-10.0, 10.0)
    yaw: tuple[float, float] = (-180.0, 180.0)
    hfov: float = 60.0
    vfov: float = 46.8  # 4:3 image with hfov 60 (tan(vfov/2) = 0.75 tan(hfov/2))
    width: int = 512
    height: int = 384


def _inside(bounds, s: dict, r: PoseRanges) -> np.ndarray:
    """Which candidate poses see ground only, all of it inside ``bounds``."""
    minx, miny, maxx, maxy = bounds
    fx, fy, cx, cy = intrinsics_from_fov(r.hfov, r.vfov, r.width, r.height)
    fp = footprints(s["x"], s["y"], s["alt"], s["roll"], s["pitch"], s["yaw"],
                    Intrinsics(fx, fy, cx, cy, r.width, r.height), max_range=1e7)
    c = fp.corners
    return fp.ok & (c[..., 0].min(1) >= minx) & (c[..., 0].max(1) <= maxx) & \
        (c[..., 1].min(1) >= miny) & (c[..., 1].max(1) <= maxy)


def _finish(out: dict[str, list], n: int, r: PoseRanges) -> dict[str, np.ndarray]:
    """The first n kept poses with image names and the camera columns."""
    res = {k: np.concatenate(v)[:n] for k, v in out.items()}
    res["image"] = np.array([f"{i:06d}.png" for i in range(n)])
    res["hfov"], res["vfov"] = np.full(n, r.hfov), np.full(n, r.vfov)
    res["width"], res["height"] = np.full(n, r.width, dtype=np.int64), np.full(n, r.height, dtype=np.int64)
    return res


def sample_poses(
    bounds: tuple[float, float, float, float], n: int, seed: int = 0, ranges: PoseRanges | None = None,
    max_tries: int = 200,
) -> dict[str, np.ndarray]:
    """Poses drawn uniformly over a box, each with its whole footprint inside.

    Args:
        bounds: (minx, miny, maxx, maxy) metres.
        n: how many.
        seed: the draw's seed.
        ranges: altitude, attitude and camera ranges (PoseRanges defaults).
        max_tries: draws per pose before giving up.

    Returns:
        Column name -> (n,) array, in docs/poses.md's columns.
    """
    r = ranges or PoseRanges()
    rng = np.random.default_rng(seed)
    minx, miny, maxx, maxy = bounds
    out: dict[str, list] = {k: [] for k in ("x", "y", "alt", "roll", "pitch", "yaw")}
    have = 0
    for _ in range(max_tries):
        m = max(64, 2 * (n - have))
        s = {
            "x": rng.uniform(minx, maxx, m),
            "y": rng.uniform(miny, maxy, m),
            "alt": rng.uniform(*r.alt, m),
            "roll": rng.uniform(*r.roll, m),
            "pitch": rng.uniform(*r.pitch, m),
            "yaw": rng.uniform(*r.yaw, m),
        }
        inside = _inside(bounds, s, r)
        for k in out:
            out[k].append(s[k][inside])
        have += int(inside.sum())
        if have >= n:
            break
    if have < n:
        raise UsageError(
            f"could place only {have} of {n} poses with the footprint inside the mosaic; "
            "lower the altitude range or use a larger mosaic"
        )
    return _finish(out, n, r)


def sample_flight_lines(
    bounds: tuple[float, float, float, float], n: int, seed: int = 0, ranges: PoseRanges | None = None,
    overlap: float = 0.6, max_lines: int = 100_000,
) -> dict[str, np.ndarray]:
    """Poses along straight survey lines, as a mapping flight flies.

    Args:
        bounds: (minx, miny, maxx, maxy) metres; only poses whose whole footprint lies inside are kept.
        n: how many.
        seed: the draw's seed.
        ranges: altitude, attitude and camera ranges.
        overlap: consecutive views overlap by this share of the footprint length.
        max_lines: lines tried before giving up.

    Returns:
        Column name -> (n,) array; each line has one altitude and heading (yaw follows the line, +-5 degrees).
    """
    r = ranges or PoseRanges()
    if not 0.0 <= overlap < 1.0:
        raise UsageError(f"overlap {overlap}: must lie in [0, 1)")
    rng = np.random.default_rng(seed)
    minx, miny, maxx, maxy = bounds
    out: dict[str, list] = {k: [] for k in ("x", "y", "alt", "roll", "pitch", "yaw")}
    have = 0
    for _ in range(max_lines):
        alt = rng.uniform(*r.alt)
        heading = rng.uniform(*r.yaw)
        step = max(1.0, (1 - overlap) * 2 * alt * np.tan(np.radians(r.vfov / 2)))
        length = rng.uniform(0.3, 1.0) * max(maxx - minx, maxy - miny)
        k = max(1, int(length // step))
        x0, y0 = rng.uniform(minx, maxx), rng.uniform(miny, maxy)
        t = np.arange(k) * step
        h = np.radians(heading)
        s = {
            "x": x0 + t * np.sin(h), "y": y0 + t * np.cos(h), "alt": alt + rng.normal(0, 0.01 * alt, k),
            "roll": rng.uniform(*r.roll, k), "pitch": rng.uniform(*r.pitch, k),
            "yaw": np.clip(heading + rng.uniform(-5, 5, k), -360, 360),
        }
        inside = _inside(bounds, s, r)
        for key in out:
            out[key].append(s[key][inside])
        have += int(inside.sum())
        if have >= n:
            break
    if have < n:
        raise UsageError(f"could place only {have} of {n} poses on flight lines inside the mosaic")
    return _finish(out, n, r)


POSE_FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".jsonl": "jsonl", ".ndjson": "jsonl"}


def write_poses(path, poses: dict[str, np.ndarray], overwrite: bool = False) -> None:
    """The poses in docs/poses.md's columns, atomically, in the format the name says (CSV, Parquet or JSON
    Lines: the extensions pair reads them by).

    Args:
        path: the file (.csv, .parquet / .pq, .jsonl / .ndjson).
        poses: column name -> array.
        overwrite: replace an existing file.

    Raises:
        UsageError: a name whose format is not one of these (it could not be read back).
    """
    path = Path(path)
    kind = POSE_FORMATS.get(path.suffix.lower())
    if kind is None:
        raise UsageError(f"--out {path}: pose files are written (and read) by their extension; name it .csv, "
                         ".parquet or .jsonl")
    refuse_existing(path, overwrite)
    order = ["image", "x", "y", "alt", "roll", "pitch", "yaw", "hfov", "vfov", "width", "height"]
    table = pa.table({k: poses[k] for k in order if k in poses})
    with atomic_path(path) as tmp:
        if kind == "csv":
            csv.write_csv(table, tmp)
        elif kind == "parquet":
            pq.write_table(table, tmp)
        else:
            with open(tmp, "w") as fh:
                for row in table.to_pylist():
                    fh.write(json.dumps(row) + "\n")
