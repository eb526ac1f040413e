"""`gtauav show localization`: one query's match with its chosen tile, as `gtauav localize` made it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from ..dataset import Dataset
from ..errors import DatasetError, UsageError
from ..matching.estimate import QueryCamera, apply, tile_to_ground
from ..matching.match import Detector, DroneView, MatchOptions, fit_view, read_gray, rematch
from ..matching.refine import read_localized
from ..tables.lock import locked
from ..tables.reports import LOCALIZED
from .canvas import save_png

INLIER, OUTLINE, TRUTH, ESTIMATE, TEXT = (0, 200, 0), (0, 255, 255), (0, 220, 0), (0, 0, 255), (255, 255, 255)


def _row(dataset, localized: Path, query_id: str) -> tuple[dict, dict]:
    table, metrics = read_localized(localized, dataset)
    rows = table.to_pylist()
    row = next((r for r in rows if r["query_id"] == query_id), None)
    if row is None:
        raise UsageError(f"{Path(localized) / LOCALIZED}: no query {query_id!r} "
                         f"(e.g. {', '.join(r['query_id'] for r in rows[:3])})")
    return row, metrics


def _match_options(settings: dict, row: dict) -> MatchOptions:
    """The matching options localize ran with, for the matcher that placed the row (a cascade's member, with
    --matcher auto)."""
    opts = MatchOptions(**{k: settings[k] for k in MatchOptions.__dataclass_fields__ if k in settings})
    return replace(opts, matcher=row["matcher"]) if row.get("matcher") else opts


@locked(reads=("dataset",))  # no writer replaces what is drawn meanwhile
def show_localization(dataset: Path, query_id: str, localized: Path, out: Path, height: int = 480) -> dict:
    """`gtauav show localization`: one query's match as a PNG.

    The drone view (left) and the chosen tile (right) with the inlier matches, the view's outline on the tile,
    the true position (green circle) and the estimate (red cross); a refused query shows its top-1 tile and
    the reason.

    Args:
        dataset: the dataset.
        query_id: the query.
        localized: a `gtauav localize` report folder.
        out: the PNG.
        height: the picture's height, pixels.

    Returns:
        {"out": the PNG's path, ...}.
    """
    ds = Dataset.of(dataset)
    row, metrics = _row(dataset, localized, query_id)
    settings = metrics["settings"]
    opts = _match_options(settings, row)
    q = next(r for r in ds.read("queries").to_pylist() if r["query_id"] == query_id)
    t = next(r for r in ds.read("tiles", ["tile_id", "path", "minx", "miny", "maxx", "maxy"]).to_pylist()
             if r["tile_id"] == row["tile_id"])
    drone_path, tile_path = ds.image(q["image"]), ds.tile_image(t["path"])
    drone, tile = cv2.imread(str(drone_path), cv2.IMREAD_COLOR), cv2.imread(str(tile_path), cv2.IMREAD_COLOR)
    if drone is None or tile is None:
        raise DatasetError(f"cannot read {drone_path if drone is None else tile_path}")
    pad = tile.shape[0] // 3  # a grey margin: the view's outline and the true position may lie past the tile
    framed = cv2.copyMakeBorder(tile, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(90, 90, 90))
    ks, kt = height / drone.shape[0], height / framed.shape[0]
    left = cv2.resize(drone, (int(round(drone.shape[1] * ks)), height), interpolation=cv2.INTER_AREA)
    right = cv2.resize(framed, (int(round(framed.shape[1] * kt)), height), interpolation=cv2.INTER_AREA)
    gap = 8
    picture = np.hstack([left, np.full((height, gap, 3), 255, np.uint8), right])
    dx = left.shape[1] + gap
    inliers = 0
    if row["localized"]:
        det = Detector(opts)  # the match localize made: the photo at the tile's scale
        cam = QueryCamera.from_row(q)
        w = cam.width or drone.shape[1]
        px = cam.ground_pixel()
        view = DroneView(drone_path, det, None if px is None else px * w / drone.shape[1], cam)  # warped as there
        tile_feats = det.detect(read_gray(tile_path))
        gsd = (t["maxx"] - t["minx"]) / tile.shape[1]
        m = max((fit_view(view, tile_feats, gsd, stage) for stage in range(view.stages())),  # the heading that fits
                key=lambda f: (f.transform is not None, f.inliers))
        m = rematch(view, m, tile_feats) if opts.second_pass else m
        if m.transform is not None:
            inliers = m.inliers
            for (u, v), (s, r) in zip(m.src, m.dst):
                cv2.line(picture, (int(u * ks), int(v * ks)), (int((s + pad) * kt) + dx, int((r + pad) * kt)), INLIER, 1, cv2.LINE_AA)
            h, w = drone.shape[:2]
            corners, _ = apply(m.transform, np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]))
            ring = np.round((corners + pad) * kt + [dx, 0]).astype(np.int32)
            cv2.polylines(picture, [ring], True, OUTLINE, 2, cv2.LINE_AA)
    to_tile = np.linalg.inv(tile_to_ground((t["minx"], t["miny"], t["maxx"], t["maxy"]), tile.shape[:2]))
    (tx, ty), (ex, ey) = (apply(to_tile, np.array([[row["true_x"], row["true_y"]], [row["x"], row["y"]]]))[0] + pad) * kt
    cv2.circle(picture, (int(tx) + dx, int(ty)), 9, TRUTH, 2, cv2.LINE_AA)
    cv2.drawMarker(picture, (int(ex) + dx, int(ey)), ESTIMATE, cv2.MARKER_CROSS, 18, 2, cv2.LINE_AA)
    if row["localized"]:
        caption = f"{query_id}: {row['inliers']} inliers on {row['tile_id']} (rank {row['tile_rank']}), error {row['error_m']:.1f} m"
        if row.get("heading_deg") is not None:
            caption += f", faces {row['heading_deg']:.0f} deg" + (" (pose yaw DISAGREES)" if row.get("heading_disagrees") else "")
    else:
        caption = f"{query_id}: NOT LOCALIZED, fallback top-1 tile centre ({row['error_m']:.0f} m off)"
    band = np.zeros((28, picture.shape[1], 3), np.uint8)
    cv2.putText(band, caption, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT, 1, cv2.LINE_AA)
    picture = np.vstack([picture, band])
    if not row["localized"]:
        why = np.zeros((24, picture.shape[1], 3), np.uint8)
        cv2.putText(why, (row["reason"] or "")[:int(picture.shape[1] / 7)], (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    TEXT, 1, cv2.LINE_AA)
        picture = np.vstack([picture, why])
    save_png(out, picture)
    return {"out": str(out), "localized": bool(row["localized"]), "inliers_drawn": inliers, "tile_id": row["tile_id"]}
