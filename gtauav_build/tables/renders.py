"""DATASET/drone/renders.parquet: what drew each rendered view (docs/formats.md).

One record per view `gtauav render` wrote: the image name, a digest of the
pose row it was drawn from, a digest of the settings (mosaic fingerprint,
style, style seed, size, renderer version), and the file's size and
modification time just after it was written. A rerun keeps a view only when
all of these still hold, so other poses or settings redraw what changed; pair
and validate refuse a view whose record names another pose than theirs.

While a run goes, each view's record is appended to renders.journal.jsonl
(after a line naming every view the run is about to write, so a view written
but not yet recorded when the run is killed is known as pending and redrawn).
The journal is folded into renders.parquet when the run ends, and by the next
run if it was killed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from .format import TABLES, write_dataset_table
from .geoparquet import read_table
from .manifest import file_stamp

RENDERS = Path(TABLES["renders"].file)
JOURNAL = Path("drone") / "renders.journal.jsonl"
PENDING = -1  # file_size of a view a run meant to write and did not record (file_stamp's "absent" too)


def read_records(dataset: Path) -> dict[str, dict]:
    """image name -> {pose_digest, settings_digest, file_size, file_mtime_ns, sun}: renders.parquet with the journal
    of an unfinished run folded in (a pending view has file_size PENDING)."""
    dataset = Path(dataset)
    records: dict[str, dict] = {}
    if (dataset / RENDERS).exists():
        t = read_table(dataset / RENDERS, ["image", "pose_digest", "settings_digest", "file_size", "file_mtime_ns"],
                       what="renders table").to_pydict()
        suns = _suns(t)
        for i, name in enumerate(t["image"]):
            records[name] = {k: t[k][i] for k in ("pose_digest", "settings_digest", "file_size", "file_mtime_ns")}
            records[name]["sun"] = suns[i] if suns else None
    journal = dataset / JOURNAL
    if journal.exists():
        with open(journal, errors="replace") as fh:
            for line in fh:
                try:
                    entry = json.loads(line)
                except json.JSONDecodeError:
                    continue  # the half line a kill left
                if not isinstance(entry, dict):
                    continue
                for name in entry.get("pending") or ():
                    records[str(name)] = {"pose_digest": "", "settings_digest": "", "file_size": PENDING,
                                          "file_mtime_ns": PENDING, "sun": None}
                if isinstance(entry.get("image"), str):
                    records[entry["image"]] = {k: entry.get(k) for k in
                                               ("pose_digest", "settings_digest", "file_size", "file_mtime_ns", "sun")}
    return records


def drawn_as(record: dict | None, path: Path) -> bool:
    """True when ``path`` is still the file its record describes (not pending, not replaced since)."""
    return (record is not None and record["file_size"] != PENDING
            and file_stamp(path) == (record["file_size"], record["file_mtime_ns"]))


def view_mismatch(record: dict | None, path: Path, pose_digest: str) -> str | None:
    """Why the view at ``path`` does not show the pose of digest ``pose_digest``.

    Args:
        record: the view's render record (drone/renders.parquet), or None.
        path: the view's file.
        pose_digest: the digest of the pose row that should be shown.

    Returns:
        "pending" (an interrupted render meant to write it), "other pose" (drawn from another pose, file unchanged
        since), or None (no record, a file replaced since it was drawn, or the same pose).
    """
    if record is None:
        return None
    if record["file_size"] == PENDING:
        return "pending"
    if drawn_as(record, path) and record["pose_digest"] != pose_digest:
        return "other pose"
    return None


def write_records(dataset: Path, records: dict[str, dict]) -> None:
    """renders.parquet from ``records`` (views whose files are gone left out), atomically; the journal removed."""
    dataset = Path(dataset)
    images = dataset / "drone" / "images"
    names = sorted(n for n, r in records.items() if r["file_size"] != PENDING and (images / n).exists())
    write_dataset_table(dataset, "renders", {
        "image": np.array(names, dtype=str),
        "pose_digest": np.array([records[n]["pose_digest"] for n in names], dtype=str),
        "settings_digest": np.array([records[n]["settings_digest"] for n in names], dtype=str),
        "file_size": np.array([records[n]["file_size"] for n in names], dtype=np.int64),
        "file_mtime_ns": np.array([records[n]["file_mtime_ns"] for n in names], dtype=np.int64),
        "sun_azimuth": _suns_column(records, names, 0),
        "sun_elevation": _suns_column(records, names, 1),
    })
    (dataset / JOURNAL).unlink(missing_ok=True)


def _suns_column(records: dict, names: list, k: int) -> pa.Array:
    """The records' sun azimuths (k = 0) or elevations (1), degrees; null for a view drawn without a sun."""
    values = []
    for n in names:
        sun = records[n].get("sun")
        try:
            values.append(float(sun[k]))
        except (TypeError, ValueError, IndexError):
            values.append(None)
    return pa.array(values, type=pa.float64())


def _suns(t: dict) -> list | None:
    """The [azimuth, elevation] of each record of renders.parquet's columns ``t`` (None where null), or None for a
    table written before views had a sun."""
    if "sun_azimuth" not in t or "sun_elevation" not in t:
        return None
    return [None if a is None or e is None else [a, e] for a, e in zip(t["sun_azimuth"], t["sun_elevation"])]


class Journal:
    """Append-only record of one render run (see the module docstring); the caller holds the writer lock."""

    def __init__(self, dataset: Path):
        self.path = Path(dataset) / JOURNAL
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a")

    def pending(self, names) -> None:
        """Name every view the run is about to write, before it writes any."""
        self._write({"pending": [str(n) for n in names]})

    def done(self, name: str, pose_digest: str, settings_digest: str, path: Path, sun=None) -> None:
        """Record a view just written.

        Args:
            name: the view's image name.
            pose_digest: the digest of the pose row it shows.
            settings_digest: the digest of the render settings it was drawn with.
            path: its file, whose size and modification time are recorded as they are now.
            sun: the synth/sunlight.py Sun it was lit by, or None.
        """
        size, mtime = file_stamp(path)
        self._write({"image": name, "pose_digest": pose_digest, "settings_digest": settings_digest,
                     "file_size": size, "file_mtime_ns": mtime,
                     "sun": None if sun is None else [sun.azimuth, sun.elevation]})

    def _write(self, entry: dict) -> None:
        self._fh.write(json.dumps(entry) + "\n")
        self._fh.flush()

    def close(self) -> None:
        """Close the file (the records stay in it until :func:`write_records` folds them)."""
        self._fh.close()
