"""`gtauav show map|query|stats`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import shapely

from ..dataset import Dataset
from ..errors import DatasetError, UsageError
from ..geo.footprint import CORNER_NAMES, corner_polygons, corners_from_columns
from ..matching.refine import read_localized
from ..tables.atomic import atomic_path, write_text_atomic
from ..tables.lock import locked
from .canvas import legend, save_png, scale_bar, stitch

# BGR colours of the pictures (docs/inspect.md)
TRAIN, TEST, BOUNDARY = (255, 140, 0), (0, 140, 255), (255, 0, 255)
FOOTPRINT, POSITIVE, SEMI, TOP_EDGE = (0, 255, 255), (0, 200, 0), (0, 165, 255), (0, 0, 255)


def _queries(ds: Dataset):
    """Query rows and footprints in metres of their map, rings in image-corner order (tl, tr, br, bl), so the
    first edge is the image's top edge; None where a query has no footprint (e.g. imported GTA-UAV queries)."""
    extra = ["map"] if ds.is_multi_map else []
    corners = [f"corner_{c}_{a}" for c in CORNER_NAMES for a in "xy"]
    q = ds.read("queries", ["query_id", "image", "split"] + extra)
    geoms = np.full(q.num_rows, None, dtype=object)
    if set(corners) <= set(q.column_names):  # imported GTA-UAV queries have none
        xy = corners_from_columns(q)
        known = np.isfinite(xy).all(axis=(1, 2))
        if known.any():
            geoms[known] = corner_polygons(xy[known])
    keep = ["query_id", "image", "split"] + extra + (["yaw"] if "yaw" in q.column_names else [])
    return q.select(keep).to_pylist(), geoms


@locked(reads=("dataset",))  # no writer replaces what is drawn meanwhile
def show_map(dataset: Path, out: Path, max_side: int = 1600, map_name: str | None = None) -> dict:
    """`gtauav show map`: the mosaic (or one map) with every footprint and the test area, as a PNG.

    Args:
        dataset: the dataset.
        out: the PNG.
        max_side: the picture's longer side, pixels.
        map_name: the map, in a dataset of several.

    Returns:
        {"out": the PNG's path, ...}.
    """
    ds = Dataset.of(dataset)
    canvas = stitch(ds, max_side=max_side, map_name=map_name)
    rows, geoms = _queries(ds)
    if map_name is not None:
        mine = [i for i, r in enumerate(rows) if r["map"] == map_name]
        rows, geoms = [rows[i] for i in mine], geoms[mine]
    # train first, then test on top: a test outline is never hidden by a train one
    for split, colour in (("train", TRAIN), ("test", TEST)):
        for r, g in zip(rows, geoms):
            if r["split"] == split and g is not None:
                canvas.polyline(np.asarray(g.exterior.coords)[:-1], colour)
    wkt = ds.section("pairing").get("split", {}).get("test_region_wkt")
    entries = [("train footprint", TRAIN), ("test footprint", TEST)]
    if wkt:
        region = shapely.from_wkt(wkt)
        for poly in getattr(region, "geoms", [region]):
            canvas.polyline(np.asarray(poly.exterior.coords)[:-1], BOUNDARY, thickness=3)
        entries.append(("test area", BOUNDARY))
    legend(canvas, entries)
    bar = scale_bar(canvas)
    save_png(out, canvas.image)
    return {"out": str(out), "gsd": canvas.gsd, "scale_bar_m": bar, "footprints": len(rows)}


@locked(reads=("dataset",))  # no writer replaces what is drawn meanwhile
def show_query(dataset: Path, query_id: str, out: Path, height: int = 480, localized: Path | None = None) -> dict:
    """`gtauav show query`: one query's drone image beside the mosaic around its footprint and pair tiles.

    Args:
        dataset: the paired dataset.
        query_id: the query.
        out: the PNG.
        height: the picture's height, pixels.
        localized: a `gtauav localize` report: a caption with the heading the match gives against the pose's yaw.

    Returns:
        {"out": the PNG's path, ...}.
    """
    ds = Dataset.of(dataset)
    dataset = ds.path
    ds.require("pairing")  # a stale or half-written pairing would draw tiles that are no longer there
    rows, geoms = _queries(ds)
    idx = next((i for i, r in enumerate(rows) if r["query_id"] == query_id), None)
    if idx is None:
        raise UsageError(f"{dataset}: no query {query_id!r} (e.g. {', '.join(r['query_id'] for r in rows[:3])})")
    fp = geoms[idx]
    pairs = [p for p in ds.read("pairs", ["query_id", "tile_id", "iou", "label", "zoom"]).to_pylist()
             if p["query_id"] == query_id]
    tiles = {t["tile_id"]: t for t in ds.read("tiles", ["tile_id", "minx", "miny", "maxx", "maxy"]).to_pylist()}
    boxes = [shapely.box(tiles[p["tile_id"]]["minx"], tiles[p["tile_id"]]["miny"], tiles[p["tile_id"]]["maxx"],
                         tiles[p["tile_id"]]["maxy"]) for p in pairs]
    if fp is None and not boxes:
        raise DatasetError(f"{dataset}: query {query_id!r} has neither a footprint nor pairs to show")
    area = shapely.union_all([g for g in (fp, *boxes) if g is not None]).bounds
    pad = 0.1 * max(area[2] - area[0], area[3] - area[1])
    bounds = (area[0] - pad, area[1] - pad, area[2] + pad, area[3] + pad)
    canvas = stitch(ds, bounds=bounds, max_side=height * 2, map_name=rows[idx].get("map"))
    scale = height / canvas.image.shape[0]
    for p, box in sorted(zip(pairs, boxes), key=lambda pb: pb[0]["iou"]):  # best drawn last, on top
        colour = POSITIVE if p["label"] == "positive" else SEMI
        xy = np.asarray(box.exterior.coords)[:-1]
        canvas.polyline(xy, colour, 2)
        c, r = canvas.to_px(xy[:, 0].min(), xy[:, 1].max())
        cv2.putText(canvas.image, f"z{p['zoom']} {p['iou']:.2f}", (int(c) + 4, int(r) + 14), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, colour, 1, cv2.LINE_AA)
    if fp is not None:
        ring = np.asarray(fp.exterior.coords)[:-1]
        canvas.polyline(ring, FOOTPRINT, 2)
        canvas.polyline(ring[:2], TOP_EDGE, 4, closed=False)  # the image's top edge: a turned view shows at once
    right = cv2.resize(canvas.image, (int(round(canvas.image.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)
    img_path = ds.image(rows[idx]["image"])
    drone = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
    if drone is None:
        drone = np.full((height, height * 4 // 3, 3), 60, np.uint8)
        cv2.putText(drone, "no drone image", (20, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
    left = cv2.resize(drone, (int(round(drone.shape[1] * height / drone.shape[0])), height), interpolation=cv2.INTER_AREA)
    left[:4] = TOP_EDGE  # the same colour on the drone image's top edge
    gap = np.full((height, 8, 3), 255, np.uint8)
    picture = np.hstack([left, gap, right])
    heading = None if localized is None else _heading_caption(dataset, localized, query_id, rows[idx].get("yaw"))
    if heading is not None:
        band = np.zeros((28, picture.shape[1], 3), np.uint8)
        colour = (0, 0, 255) if "DISAGREES" in heading else (255, 255, 255)
        cv2.putText(band, heading, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
        picture = np.vstack([picture, band])
    save_png(out, picture)
    return {"out": str(out), "pairs": len(pairs), "left_width": left.shape[1], "crop_origin": (canvas.x0, canvas.y0),
            "crop_gsd": canvas.gsd / scale, "heading": heading}


def _heading_caption(dataset, localized: Path, query_id: str, yaw) -> str:
    """What a localize report says of the query's heading, in one line."""
    row = next((r for r in read_localized(localized, dataset)[0].to_pylist() if r["query_id"] == query_id), None)
    if row is None or not row["localized"] or row.get("heading_deg") is None:
        return f"{query_id}: not localized in {localized}, no matched heading"
    text = f"{query_id}: the match faces {row['heading_deg']:.0f} deg"
    if yaw is None or row.get("heading_disagrees") is None:
        return text + " (the pose has no yaw to compare)"
    verdict = "DISAGREES" if row["heading_disagrees"] else "agrees"
    return text + f", the pose's yaw {float(yaw) % 360:.0f} deg: {verdict} ({row['heading_gap_deg']:.0f} deg apart)"


@locked(reads=("dataset",))  # no writer replaces what is drawn meanwhile
def show_stats(dataset: Path, out: Path) -> dict:
    """Histograms of the dataset (altitude, angles, IoU, positives per query, pairs per level) as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dataset, out = Path(dataset), Path(out)
    ds = Dataset(dataset)
    ds.require("pairing")
    q = ds.read("queries", ["alt", "pitch", "roll", "yaw", "n_positive"]).to_pydict()
    p = ds.read("pairs", ["iou", "zoom", "label"]).to_pydict()
    if not q["alt"]:
        raise DatasetError(f"{dataset}: queries.parquet is empty")
    panels = {
        "altitude (m)": np.asarray(q["alt"], float),
        "pitch (deg)": np.asarray(q["pitch"], float),
        "roll (deg)": np.asarray(q["roll"], float),
        "yaw (deg)": np.asarray(q["yaw"], float),
        "IoU of pairs": np.asarray(p["iou"], float),
        "positives per query": np.asarray(q["n_positive"], float),
    }
    stats = {}
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    for ax, (name, values) in zip(axes.flat, panels.items()):
        if name == "positives per query":
            bins = np.arange(values.max() + 2) - 0.5
        else:
            bins = 20
        counts, edges, _ = ax.hist(values, bins=bins, color="#3a7ebf")
        ax.set_title(name)
        stats[name] = {"count": int(len(values)), "mean": float(values.mean()), "min": float(values.min()),
                       "max": float(values.max()), "bins": edges.tolist(), "counts": counts.astype(int).tolist()}
    zooms = np.asarray(p["zoom"], int)
    labels = np.asarray(p["label"])
    uz = np.unique(zooms)
    ax = axes.flat[6]
    per = {lab: [int(((zooms == z) & (labels == lab)).sum()) for z in uz] for lab in ("positive", "semipositive")}
    ax.bar(uz - 0.2, per["positive"], 0.4, label="positive")
    ax.bar(uz + 0.2, per["semipositive"], 0.4, label="semi-positive")
    ax.set_title("pairs per zoom level")
    ax.legend()
    axes.flat[7].axis("off")
    stats["pairs per zoom"] = {"zooms": uz.tolist(), **per}
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "stats.png") as tmp:
        fig.savefig(tmp, dpi=90, bbox_inches="tight")
    plt.close(fig)
    write_text_atomic(out / "stats.json", json.dumps(stats, indent=1) + "\n")
    lines = ["| quantity | count | mean | min | max |", "|---|---|---|---|---|"]
    for name, s in stats.items():
        if "mean" in s:
            lines.append(f"| {name} | {s['count']} | {s['mean']:.3f} | {s['min']:.3f} | {s['max']:.3f} |")
    lines += ["", "| zoom | positive | semi-positive |", "|---|---|---|"]
    for z, a, b in zip(uz, per["positive"], per["semipositive"]):
        lines.append(f"| {z} | {a} | {b} |")
    write_text_atomic(out / "stats.md", "\n".join(lines) + "\n")
    return {"out": str(out), **{k: v.get("count") for k, v in stats.items() if "count" in v}}
