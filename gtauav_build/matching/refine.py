"""`gtauav poses refine`: a pose file with the position and heading each localized photo's match implies.

For bad metadata (a flipped yaw, a drifting GPS) and re-pairing: every query of
the dataset gets a row; a localized one takes the camera position the match
gives (camera_x, camera_y of localized.parquet: the homography decomposed with
the query's intrinsics; else the estimate itself when it was made with
--query-location camera) and the matched heading as its yaw. Altitude, roll,
pitch and the camera stay as the metadata says. position_source and
yaw_source say which rows changed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
from pyarrow import csv

from ..dataset import Dataset
from ..errors import DatasetError
from ..tables.atomic import atomic_path, refuse_existing
from ..tables.manifest import MANIFEST_NAME
from ..tables.reports import LOCALIZE_REPORT, LOCALIZED, METRICS_JSON, Report

CAMERA_COLUMNS = ("alt", "roll", "pitch", "fx", "fy", "cx", "cy", "width", "height")


def read_localized(folder: Path, dataset=None) -> tuple[pa.Table, dict]:
    """localized.parquet and metrics.json of a finished `gtauav localize` report, checked to be a report on
    ``dataset`` (its queries table as it is now) when given; else a one-line error."""
    report = Report(folder, LOCALIZE_REPORT, needs=(LOCALIZED,))
    metrics = report.record()
    if "localized" not in metrics:
        raise DatasetError(f"{report / METRICS_JSON}: not a `gtauav localize` report (an eval report?); give the "
                           "folder `gtauav localize --out` wrote")
    if dataset is not None:
        _same_dataset(Path(folder), metrics, Dataset.of(dataset))
    return report.table(LOCALIZED, ["query_id", "localized", "x", "y"]), metrics


def _same_dataset(folder: Path, metrics: dict, ds: Dataset) -> None:
    """Refuse a report made on another dataset, or on this one before its queries were paired again."""
    recorded = metrics.get("dataset_fingerprint")
    if recorded is None:  # a report from before fingerprints: only a path naming another dataset tells
        named = Path(str(metrics.get("dataset", "")))
        same = not (named / MANIFEST_NAME).is_file() or named.resolve() == ds.path.resolve()
    else:
        same = recorded == ds.fingerprints(("queries",))
    if not same:
        raise DatasetError(f"{folder}: a localize report on {metrics.get('dataset')!s}"
                           + ("" if recorded is None else " (or on this dataset before it was paired again)")
                           + f", not on {ds.path} as it is now; run `gtauav localize {ds.path} --out NEW` and give that")


def refine_poses(dataset: Path, localized: Path, out: Path, overwrite: bool = False) -> dict:
    """`gtauav poses refine`: each query's pose with what its match measured.

    Args:
        dataset: the dataset.
        localized: a `gtauav localize` report folder.
        out: the pose CSV to write (docs/poses.md columns).
        overwrite: replace it.

    Returns:
        {out, queries, position_from_match, ...}: what was written and how many poses took the match's
        position and heading.
    """
    ds = Dataset.of(dataset)
    ds.require("pairing")
    out = Path(out)
    refuse_existing(out, overwrite)
    loc, metrics = read_localized(localized, ds)
    multi = ds.is_multi_map
    q = ds.read("queries", ["query_id", "image", "cam_x", "cam_y", "yaw", *CAMERA_COLUMNS, *(["map"] if multi else [])])
    rows = {r["query_id"]: r for r in loc.to_pylist()}
    from_camera = metrics.get("settings", {}).get("query_location") == "camera"
    cols: dict[str, list] = {k: [] for k in ("image", *(("map",) if multi else ()), "x", "y", "yaw", *CAMERA_COLUMNS,
                                             "position_source", "yaw_source", "heading_gap_deg")}
    for r in q.to_pylist():
        m = rows.get(r["query_id"]) or {}
        same_map = not multi or m.get("map") == r.get("map")
        if m.get("localized") and same_map and m.get("camera_x") is not None:
            xy, pos_src = (m["camera_x"], m["camera_y"]), "match (camera from the homography)"
        elif m.get("localized") and same_map and from_camera:
            xy, pos_src = (m["x"], m["y"]), "match (point under the camera)"
        else:
            xy, pos_src = (r["cam_x"], r["cam_y"]), "metadata"
        heading = m.get("heading_deg") if m.get("localized") and same_map else None
        cols["image"].append(r["image"])
        if multi:
            cols["map"].append(r["map"])
        cols["x"].append(float(xy[0]))
        cols["y"].append(float(xy[1]))
        cols["yaw"].append(float(heading) if heading is not None else r["yaw"])
        for c in CAMERA_COLUMNS:
            cols[c].append(r[c])
        cols["position_source"].append(pos_src)
        cols["yaw_source"].append("match" if heading is not None else "metadata")
        cols["heading_gap_deg"].append(m.get("heading_gap_deg"))
    with atomic_path(out) as tmp:
        csv.write_csv(pa.table({k: pa.array(v, type=pa.float64() if k == "heading_gap_deg" else None)
                                for k, v in cols.items()}), tmp)
    moved = sum(s != "metadata" for s in cols["position_source"])
    turned = int(np.sum([g is not None and g > metrics.get("heading", {}).get("tolerance_deg", 30.0)
                         for g in cols["heading_gap_deg"]]))
    return {"out": out, "queries": len(cols["image"]), "position_from_match": moved,
            "yaw_from_match": sum(s == "match" for s in cols["yaw_source"]), "heading_disagreed": turned}
