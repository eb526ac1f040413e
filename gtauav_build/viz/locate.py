"""`gtauav show locate`: one photo's fix on the map, as `gtauav locate` found it."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..dataset import Dataset
from ..errors import InputError, UsageError
from ..matching.estimate import apply
from ..matching.match import image_size
from ..tables.images import read_image
from ..tables.reports import FIXES, FIXES_PARQUET, Report
from .canvas import save_png, stitch

OUTLINE, FIX, TILE, TEXT = (0, 255, 255), (0, 0, 255), (0, 200, 0), (255, 255, 255)


def show_locate(fixes: Path, image: str, out: Path, height: int = 480) -> dict:
    """`gtauav show locate`: one photo's fix as a PNG.

    The photo (left) beside the map around its fix (right): the matched view's outline (yellow), the chosen
    tile (green) and the fix (red cross); a photo that was not located shows its reason.

    Args:
        fixes: a `gtauav locate` folder.
        image: the photo's name.
        out: the PNG.
        height: the picture's height, pixels.

    Returns:
        {"out": the PNG's path, ...}.
    """
    report = Report(fixes, FIXES, needs=(FIXES_PARQUET,))
    summary = report.record()
    rows = report.table(FIXES_PARQUET, ["image", "localized"]).to_pylist()
    row = next((r for r in rows if r["image"] == image or Path(r["image"]).name == image), None)
    if row is None:
        raise UsageError(f"{report / FIXES_PARQUET}: no photo {image!r} (e.g. {', '.join(Path(r['image']).name for r in rows[:3])})")
    try:  # the table names the file: read it as any image we did not write (no FIFO, bounded decode)
        photo = read_image(Path(row["image"]), min_side=height)
    except InputError:
        photo = np.full((height, height * 4 // 3, 3), 60, np.uint8)
    left = cv2.resize(photo, (int(round(photo.shape[1] * height / photo.shape[0])), height), interpolation=cv2.INTER_AREA)
    caption = f"{Path(row['image']).name}: NOT LOCATED: {row['reason']}"
    right = None
    if row["localized"]:
        ds = Dataset(summary["dataset"])
        g = np.asarray(row["image_to_ground"], np.float64).reshape(3, 3)
        w, h = image_size(Path(row["image"])) or (photo.shape[1] * 4, photo.shape[0] * 4)  # G takes the photo's pixels
        ring, _ = apply(g, np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]))
        t = next(r for r in ds.read("tiles", ["tile_id", "minx", "miny", "maxx", "maxy"]).to_pylist()
                 if r["tile_id"] == row["tile_id"])
        box = np.array([[t["minx"], t["maxy"]], [t["maxx"], t["maxy"]], [t["maxx"], t["miny"]], [t["minx"], t["miny"]]])
        pts = np.vstack([ring, box, [[row["x"], row["y"]]]])
        lo, hi = pts.min(0), pts.max(0)
        pad = 0.15 * float(max(hi - lo))
        canvas = stitch(ds, bounds=(lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad), max_side=height * 2,
                        map_name=row.get("map"))
        canvas.polyline(box, TILE, 2)
        canvas.polyline(ring, OUTLINE, 2)
        c, r = canvas.to_px(row["x"], row["y"])
        cv2.drawMarker(canvas.image, (int(c), int(r)), FIX, cv2.MARKER_CROSS, 22, 2, cv2.LINE_AA)
        right = cv2.resize(canvas.image, (int(round(canvas.image.shape[1] * height / canvas.image.shape[0])), height),
                           interpolation=cv2.INTER_AREA)
        where = f"{row['lat']:.6f}, {row['lon']:.6f}" if row.get("lat") is not None else f"{row['x']:.1f}, {row['y']:.1f}"
        heading = "" if row.get("heading_deg") is None else f", facing {row['heading_deg']:.0f} deg"
        caption = f"{Path(row['image']).name}: {where}{heading}; {row['inliers']} inliers on {row['tile_id']} (rank {row['tile_rank']})"
    parts = [left] if right is None else [left, np.full((height, 8, 3), 255, np.uint8), right]
    picture = np.hstack(parts)
    band = np.zeros((28, picture.shape[1], 3), np.uint8)
    cv2.putText(band, caption[: int(picture.shape[1] / 7)], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT, 1, cv2.LINE_AA)
    save_png(out, np.vstack([picture, band]))
    return {"out": str(out), "localized": bool(row["localized"])}
