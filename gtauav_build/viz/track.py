"""`gtauav show track`: a track over its map, coloured by where each position came from, with the truth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from pyarrow import csv

from ..dataset import Dataset
from ..errors import InputError
from ..tables.lock import locked
from ..tables.reports import INDEX, TRACK, TRACK_PARQUET, Report
from .canvas import Canvas, legend, save_png, scale_bar, stitch

COLOURS = {"map": (0, 0, 255), "flow": (0, 220, 255), "none": (255, 0, 255)}  # BGR: red, yellow, magenta
TRUTH = (255, 255, 0)  # BGR cyan
MIN_SIDE = 900  # pixels: the picture's longer side at least


def show_track(track_dir: Path, out: Path, truth: Path | None = None, max_side: int = 1400) -> dict:
    """`gtauav show track`: the track as a PNG.

    Args:
        track_dir: a `gtauav track` folder.
        out: the PNG.
        truth: a CSV of frame, x, y (the video's truth: by default VIDEO-STEM.truth.csv beside the video, when
            there is one, as `gtauav synth flight` writes it).
        max_side: the picture's longer side, pixels.

    Returns:
        {"out", "frames", "error_median_m"} (the error where a truth was drawn).
    """
    report = Report(track_dir, TRACK, needs=(TRACK_PARQUET,))
    summary = report.record()
    index = Report(summary["index"], INDEX).record()
    return _draw(Dataset(index["dataset"]), report, summary, out, truth, max_side)


@locked(reads=("ds",))
def _draw(ds: Dataset, track: Report, summary: dict, out: Path, truth, max_side: int) -> dict:
    rows = [r for r in track.table(TRACK_PARQUET, ["frame", "x", "y", "source"]).to_pylist() if r["x"] is not None]
    if not rows:
        raise InputError(f"{track.path}: the track placed no frame; nothing to draw")
    xy = np.array([[r["x"], r["y"]] for r in rows])
    truth = Path(truth) if truth is not None else Path(summary["video"]).with_name(
        Path(summary["video"]).stem + ".truth.csv")
    true_xy = _truth(truth, [r["frame"] for r in rows]) if truth.is_file() else None
    pts = xy if true_xy is None else np.vstack([xy, true_xy[np.isfinite(true_xy).all(1)]])
    lo, hi = pts.min(0), pts.max(0)
    pad = 0.1 * float(max(hi - lo)) + 20.0
    canvas = stitch(ds, bounds=(lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad), max_side=max_side)
    grow = MIN_SIDE / max(canvas.image.shape[:2])
    if grow > 1:  # a short track on coarse tiles: enlarge the picture so the lines can be told apart
        canvas = Canvas(cv2.resize(canvas.image, None, fx=grow, fy=grow, interpolation=cv2.INTER_LINEAR), canvas.x0,
                        canvas.y0, canvas.gsd / grow)
    for (a, b), r in zip(zip(xy[:-1], xy[1:]), rows[1:]):
        canvas.polyline(np.array([a, b]), COLOURS.get(r["source"], (128, 128, 128)), 3, closed=False)
    if true_xy is not None:  # on top, thin: where it hides under the track, the track is right
        canvas.polyline(true_xy[np.isfinite(true_xy).all(1)], TRUTH, 1, closed=False)
    for r, p in zip(rows, xy):
        if r["source"] == "map":
            c, rr = canvas.to_px(p[0], p[1])
            cv2.circle(canvas.image, (int(c), int(rr)), 4, COLOURS["map"], -1, cv2.LINE_AA)
    entries = [("map fix", COLOURS["map"]), ("optical flow", COLOURS["flow"]), ("predicted", COLOURS["none"])]
    legend(canvas, entries + ([("truth", TRUTH)] if true_xy is not None else []))
    scale_bar(canvas)
    save_png(out, canvas.image)
    err = None
    if true_xy is not None:
        e = np.hypot(*(xy - true_xy).T)
        err = float(np.nanmedian(e))
    return {"out": str(out), "frames": len(rows), "error_median_m": err}


def _truth(path: Path, frames: list[int]) -> np.ndarray:
    """(len(frames), 2) truth positions of the frames (NaN where the truth has none)."""
    t = csv.read_csv(path).to_pydict()
    if not {"frame", "x", "y"} <= set(t):
        raise InputError(f"{path}: a truth table needs frame, x, y columns (as `gtauav synth flight` writes)")
    by = {int(f): (x, y) for f, x, y in zip(t["frame"], t["x"], t["y"])}
    return np.array([by.get(f, (np.nan, np.nan)) for f in frames], np.float64)
