"""DATASET/flags.parquet: queries and tiles `gtauav validate` flagged, read by `pair --drop-flagged`.

It sits with the tables (the bottom layer) so that the validator, which reads
pairs, and pairing, which reads flags, never import each other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .geoparquet import read_table, write_table

FLAGS = "flags.parquet"


def write_flags(dataset: Path, flags: list[tuple[str, str, float, str]]) -> None:
    """(kind, id, score, reason) rows, kind 'query' or 'tile'."""
    write_table(Path(dataset) / FLAGS, {
        "kind": np.array([f[0] for f in flags], dtype=str),
        "id": np.array([f[1] for f in flags], dtype=str),
        "score": np.array([f[2] for f in flags], dtype=np.float64),
        "reason": np.array([f[3] for f in flags], dtype=str),
    })


def read_flags(dataset: Path) -> dict[str, set]:
    """Flagged ids by kind: {'query': {...}, 'tile': {...}}."""
    path = Path(dataset) / FLAGS
    if not path.exists():
        raise DatasetError(f"{path} not found: run `gtauav validate {dataset}` first (it writes the flags)")
    t = read_table(path).to_pydict()
    out = {"query": set(), "tile": set()}
    for k, i in zip(t["kind"], t["id"]):
        out.setdefault(k, set()).add(i)
    return out
