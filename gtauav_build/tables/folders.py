"""What a folder holds, told by the file each command commits last, and where an output may go.

A command writes its folder's files first and its marker last (dataset.json, index.json,
metrics.json, summary.json, a run's log.jsonl; a track folder is told by its track.csv), so the
marker says what the folder is. An
output folder may hold only its own kind: `index --out` pointed at a dataset would replace
its tiles.parquet, `locate --out` into an index would mix fixes with its files.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError
from .manifest import MANIFEST_NAME
from .reports import INDEX_JSON, LAST_PT, METRICS_JSON, SUMMARY_JSON, TRACK_CSV, TRAIN_LOG

MARKERS = (("dataset", MANIFEST_NAME), ("index", INDEX_JSON), ("training run", TRAIN_LOG),
           ("training run", LAST_PT), ("report", METRICS_JSON), ("track", TRACK_CSV), ("fixes", SUMMARY_JSON))


def folder_kind(folder: Path) -> tuple[str, str] | None:
    """(kind, marker) of the gtauav folder ``folder`` (a dataset, index, training run, report, fixes), or None."""
    folder = Path(folder)
    return next(((kind, marker) for kind, marker in MARKERS if (folder / marker).is_file()), None)


def refuse_output(out: Path, kind: str, inputs: tuple = (), flag: str = "--out") -> None:
    """Refuse ``out`` as the folder of a new ``kind`` when it is another kind's folder, or one of the
    ``inputs`` folders (or inside one): a UsageError naming the flag, what lives there and the fix.

    Args:
        out: the output folder.
        kind: what will be written there (a folder of the same kind is replaced under --overwrite).
        inputs: (what, folder) pairs the command reads, e.g. ("index", INDEX).
        flag: the option named in the message.
    """
    out = Path(out)
    here = folder_kind(out)
    if here is not None and here[0] != kind:
        raise UsageError(f"{flag} {out}: that folder holds a {here[0]} ({here[1]}); writing a "
                         f"{kind} there would mix with or replace its files: give a folder of its own")
    resolved = out.resolve()
    for what, folder in inputs:
        if folder is not None and resolved.is_relative_to(Path(folder).resolve()):
            raise UsageError(f"{flag} {out}: that is inside the {what} {folder} this command reads; give a "
                             f"folder of its own (e.g. beside it)")
