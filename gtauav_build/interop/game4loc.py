"""Export a dataset as the official GTA-UAV / Game4Loc meta files.

Files: ``{same|cross}-area-drone2sate-{train|test}.json`` (the prefix from the
dataset's split kind), each a JSON list with one entry per query that has at
least one pair, as in the GTA-UAV README:

    drone_img_dir, drone_img_name, drone_loc_x_y, sate_img_dir,
    pair_pos_sate_img_list / _weight_list / _loc_x_y_list         (IoU > pos)
    pair_pos_semipos_sate_img_list / _weight_list / _loc_x_y_list (IoU > semi, positives included)
    drone_metadata: height, drone_roll/pitch/yaw, cam_roll/pitch/yaw

Locations follow GTA-UAV's map convention: x metres east of the mosaic's west
edge, y metres *south* of its north edge (image row direction). Our angles are
the camera's, in docs/conventions.md; they fill both the drone_* and cam_*
fields (GTA-UAV's own cam_* angles use the game's axes and differ).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..dataset import Dataset
from ..errors import DatasetError
from ..tables.atomic import refuse_existing, temporary_path, write_text_atomic
from ..tables.labels import POSITIVE
from ..tables.lock import locked
from ..tables.manifest import file_sha256


def _number(v) -> float | None:
    """A finite value as a float, else None: the meta files stay strict JSON (no NaN)."""
    return float(v) if v is not None and np.isfinite(v) else None


@locked("out", "dataset")
def export_game4loc(dataset: Path, out: Path | None = None, overwrite: bool = False) -> list[Path]:
    """`gtauav export game4loc`: the official GTA-UAV meta files of a dataset of one map.

    Args:
        dataset: the paired dataset; its writer lock is held.
        out: the folder to write to (default: the dataset); its lock is held too.
        overwrite: replace meta files gtauav did not commit (an interrupted export is redone without it).

    Returns:
        The train and test meta files.

    Raises:
        DatasetError: stale or unfinished pairs, several maps, or files in the way.
    """
    dataset = Path(dataset)
    out = Path(out) if out else dataset
    ds = Dataset(dataset)
    kind = ds.require("pairing")["pairing"]["split"]["kind"]
    files = {s: out / f"{kind}-drone2sate-{s}.json" for s in ("train", "test")}
    marker = out / f"{kind}-drone2sate.export.json"  # the commit record: both files' hashes, written last
    if not _interrupted(files, marker):
        for path in files.values():
            refuse_existing(path, overwrite)
    entries = _entries(ds, *_one_map(ds))
    out.mkdir(parents=True, exist_ok=True)
    _commit(files, marker, entries)
    return list(files.values())


def _one_map(ds: Dataset) -> tuple[dict, str]:
    """The grid (as dataset.json holds it) and satellite folder of the dataset's one map: the Game4Loc format
    describes one map in one frame."""
    tiles = ds.section("tiles")
    if not ds.is_multi_map:
        return tiles["grid"], "satellite"
    maps = tiles["maps"]
    if len(maps) != 1:
        raise DatasetError(
            f"{ds.path}: holds several maps ({', '.join(maps)}); the Game4Loc format describes one map in one "
            "frame. Import the flight you need on its own (e.g. `gtauav import visloc ROOT DS --flights 03`) "
            "and export that"
        )
    (only,) = maps.values()
    return only["grid"], f"{only['dir']}/satellite"


def _entries(ds: Dataset, grid: dict, sate_dir: str) -> dict[str, list]:
    """The meta files' entries by split: one per query with at least one pair."""
    x0, y0, size = grid["origin_x"], grid["origin_y"], grid["tile_size"]
    queries = ds.read("queries", ["query_id", "image", "loc_x", "loc_y", "alt", "split"]).to_pylist()
    pairs = ds.read("pairs", ["query_id", "tile_id", "iou", "label"]).to_pylist()
    tile_by_id = {t["tile_id"]: t for t in ds.read("tiles", ["tile_id", "path", "zoom", "offset", "x", "y",
                                                                "gsd"]).to_pylist()}
    by_query: dict[str, list] = {}
    for p in pairs:
        by_query.setdefault(p["query_id"], []).append(p)

    def names(lst):
        return [Path(tile_by_id[p["tile_id"]]["path"]).name for p in lst]

    def locs(lst):
        # from the grid indices, exactly as GTA-UAV: tile_px * (x + 1/2 + offset/T) * gsd0
        ts = [tile_by_id[p["tile_id"]] for p in lst]
        return [[((t["x"] + 0.5) * size + t["offset"]) * t["gsd"], ((t["y"] + 0.5) * size + t["offset"]) * t["gsd"]]
                for t in ts]

    entries: dict[str, list] = {"train": [], "test": []}
    for q in queries:
        ps = by_query.get(q["query_id"])
        if not ps:
            continue
        pos = [p for p in ps if p["label"] == POSITIVE]
        entries[q["split"]].append({
            "drone_img_dir": "drone/images",
            "drone_img_name": q["image"],
            "drone_loc_x_y": [float(q["loc_x"] - x0), float(y0 - q["loc_y"])],  # metres east, south of the NW corner
            "sate_img_dir": sate_dir,
            "pair_pos_sate_img_list": names(pos),
            "pair_pos_sate_weight_list": [float(p["iou"]) for p in pos],
            "pair_pos_sate_loc_x_y_list": locs(pos),
            "pair_pos_semipos_sate_img_list": names(ps),
            "pair_pos_semipos_sate_weight_list": [float(p["iou"]) for p in ps],
            "pair_pos_semipos_sate_loc_x_y_list": locs(ps),
            "drone_metadata": _metadata(q),
        })
    return entries


def _metadata(q: dict) -> dict:
    """An entry's drone_metadata: an imported GTA-UAV query's own, verbatim, else ours."""
    if q.get("source_metadata"):
        return json.loads(q["source_metadata"])
    return {"height": _number(q["alt"]),
            **{f"{who}_{angle}": _number(q.get(angle)) for who in ("drone", "cam") for angle in ("roll", "pitch", "yaw")}}


def _commit(files: dict[str, Path], marker: Path, entries: dict[str, list]) -> None:
    """Both files written in full first, then renamed together: an interrupted export never pairs a new train
    file with an old test file; the marker records both files' hashes last."""
    staged = {}
    try:
        for split, path in files.items():
            staged[path] = temporary_path(path)
            staged[path].write_text(json.dumps(entries[split], indent=1) + "\n")
        write_text_atomic(marker, json.dumps({"status": "in-progress"}) + "\n")  # until both are renamed
        for path, tmp in staged.items():
            os.replace(tmp, path)
    finally:
        for tmp in staged.values():
            tmp.unlink(missing_ok=True)
    write_text_atomic(marker, json.dumps({"status": "complete",
                                          "sha256": {p.name: file_sha256(p) for p in files.values()}}, indent=1) + "\n")


def _interrupted(files: dict[str, Path], marker: Path) -> bool:
    """True when the meta files are not as one export committed them: the record says the export was in
    progress (killed between the two renames) or its hashes no longer match. A rerun then writes both
    again without asking for --overwrite. Files with no record (an older export, or someone else's)
    are left to --overwrite."""
    if not marker.exists() or not any(p.exists() for p in files.values()):
        return False
    try:
        record = json.loads(marker.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return True
    if record.get("status") != "complete":
        return True
    return any(record.get("sha256", {}).get(p.name) != (file_sha256(p) if p.exists() else None)
               for p in files.values())
