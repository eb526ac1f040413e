"""DATASET/flags.parquet: queries and tiles `gtauav validate` flagged, read by `pair --drop-flagged`.

It sits with the tables (the bottom layer) so that the validator, which reads
pairs, and pairing, which reads flags, never import each other.

Each flag records what it was computed on: the image file's size and
modification time, and (in the table's metadata) the tiles version. Flags whose
images or tiles changed since are stale, and reading them is refused: a stale
flag would leave out a view that is fine now, or keep one that is not.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ..errors import DatasetError
from .format import TABLES, write_dataset_table
from .geoparquet import read_table
from .manifest import file_stamp

FLAGS = TABLES["flags"].file
META_KEY = "gtauav_flags"


def write_flags(dataset: Path, flags: list[tuple], tiles_version: str | None) -> None:
    """Write DATASET/flags.parquet, each flagged image's size and modification time recorded with it.

    Args:
        dataset: the dataset directory.
        flags: (kind, id, score, reason, file) rows: kind 'query' or 'tile', file the flagged image relative to
            the dataset (or None).
        tiles_version: the tiles' version the flags were computed on (stored in the file's metadata).
    """
    dataset = Path(dataset)
    stats = [_stat(dataset, f[4] if len(f) > 4 else None) for f in flags]
    write_dataset_table(dataset, "flags", {
        "kind": np.array([f[0] for f in flags], dtype=str),
        "id": np.array([f[1] for f in flags], dtype=str),
        "score": np.array([f[2] for f in flags], dtype=np.float64),
        "reason": np.array([f[3] for f in flags], dtype=str),
        "file": np.array([(f[4] if len(f) > 4 else None) or "" for f in flags], dtype=str),
        "file_size": np.array([s[0] for s in stats], dtype=np.int64),
        "file_mtime_ns": np.array([s[1] for s in stats], dtype=np.int64),
    }, extra_metadata={META_KEY: json.dumps({"tiles_version": tiles_version})})


def _stat(dataset: Path, rel: str | None) -> tuple[int, int]:
    return file_stamp(dataset / rel) if rel else (-1, -1)


def read_flags(dataset: Path, tiles_version: str | None = None) -> dict[str, set]:
    """Flagged ids by kind: {'query': {...}, 'tile': {...}}; a one-line error when the flags are stale
    (the tiles were rebuilt, or a flagged image changed, since `gtauav validate` wrote them)."""
    dataset = Path(dataset)
    path = dataset / FLAGS
    rerun = f"rerun `gtauav validate {dataset}` first"
    if not path.exists():
        raise DatasetError(f"{path} not found: run `gtauav validate {dataset}` first (it writes the flags)")
    meta = (pq.read_schema(path).metadata or {}).get(META_KEY.encode())
    if meta is None:
        raise DatasetError(f"{path}: written by an older gtauav that recorded nothing of what it checked; {rerun}")
    if json.loads(meta).get("tiles_version") != tiles_version:
        raise DatasetError(f"{path}: stale, the tiles were rebuilt after `gtauav validate` flagged them; {rerun}")
    t = read_table(path).to_pydict()
    out = {"query": set(), "tile": set()}
    for kind, item, rel, size, mtime in zip(t["kind"], t["id"], t["file"], t["file_size"], t["file_mtime_ns"]):
        if rel and _stat(dataset, rel) != (size, mtime):
            raise DatasetError(f"{path}: stale, {rel} (flagged {kind} {item}) changed after `gtauav validate` "
                               f"flagged it; {rerun}")
        out.setdefault(kind, set()).add(item)
    return out
