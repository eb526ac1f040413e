"""The run folders gtauav writes outside a dataset, in one place: each folder's files, what they hold, the file
committed last, and a reader that checks a folder before anything reads it (as tables/format.py is for a
dataset's tables).

Writers take the file names from here (``out / LOCALIZED``), readers open a folder through :class:`Report`, and
docs/formats.md's "Run folders" section is :func:`markdown_folders`' output (tests/test_format.py keeps it so;
tests/test_layers.py keeps the names spelled here only).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..errors import DatasetError
from .geoparquet import read_table

METRICS_JSON = "metrics.json"
REPORT_MD = "report.md"
PER_QUERY = "per_query.parquet"
LOCALIZED = "localized.parquet"
PLOTS = "plots"
INDEX_JSON = "index.json"
INDEX_TILES = "tiles.parquet"
INDEX_EMBEDDINGS = "embeddings.npy"
INDEX_HNSW = "hnsw.faiss"
SUMMARY_JSON = "summary.json"
FIXES_PARQUET = "fixes.parquet"
FIXES_CSV = "fixes.csv"
TRACK_CSV = "track.csv"
TRACK_PARQUET = "track.parquet"
TRACK_GPX = "track.gpx"
TRACK_GEOJSON = "track.geojson"
GRID_JSON = "grid.json"
RUNS_PARQUET = "runs.parquet"
SUMMARY_MD = "summary.md"
ABLATION_PNG = "ablation.png"
RUNS = "runs"


@dataclass(frozen=True)
class RunFile:
    """One file (or folder, ending in /) of a run folder and what it holds."""

    name: str
    meaning: str


@dataclass(frozen=True)
class RunFolder:
    """A kind of folder a command writes: its files, the one committed last (``marker``: a folder without it
    is unfinished) and the one that tells its kind (``told_by``; tables/folders.py)."""

    kind: str
    command: str
    marker: str
    files: tuple[RunFile, ...]
    told_by: str | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The folder's file names."""
        return tuple(f.name.rstrip("/") for f in self.files)

    def markdown(self) -> str:
        """The folder's file table as docs/formats.md holds it."""
        rows = [f"### {self.kind} (`{self.command}`)", "", "| file | holds |", "|---|---|"]
        for f in self.files:
            rows.append(f"| {f.name} | {f.meaning}{' (written last)' if f.name == self.marker else ''} |")
        return "\n".join(rows)


EVAL_REPORT = RunFolder("evaluation report", "gtauav eval", METRICS_JSON, (
    RunFile(METRICS_JSON, "every figure: Recall@K, AP, SDM@K, Dis@K, the settings and the data's fingerprints "
                          "(docs/metrics.md)"),
    RunFile(REPORT_MD, "the figures as a page"),
    RunFile(PER_QUERY, "one row per scored query: its rank of the first positive, AP, distances"),
    RunFile(PLOTS + "/", "recall curve and retrieval examples"),
), told_by=METRICS_JSON)
LOCALIZE_REPORT = RunFolder("localization report", "gtauav localize", METRICS_JSON, (
    RunFile(METRICS_JSON, "the localization's figures and settings (docs/localization.md)"),
    RunFile(REPORT_MD, "the figures as a page"),
    RunFile(LOCALIZED, "one GeoParquet point per query: the position, the tile matched, inliers, the reason "
                       "when refused"),
    RunFile(PLOTS + "/", "error plots"),
), told_by=METRICS_JSON)
INDEX = RunFolder("index", "gtauav index", INDEX_JSON, (
    RunFile(INDEX_JSON, "the format, the dataset and its fingerprint, the model, the search (docs/locate.md)"),
    RunFile(INDEX_TILES, "tile_id, map, zoom, path, bounds and centre of every tile, in the embeddings' order"),
    RunFile(INDEX_EMBEDDINGS, "float32 (tiles, dim), L2-normalised"),
    RunFile(INDEX_HNSW, "the approximate search index, for large galleries (--search hnsw)"),
))
FIXES = RunFolder("fixes", "gtauav locate", SUMMARY_JSON, (
    RunFile(SUMMARY_JSON, "counts, settings, the index and model used"),
    RunFile(FIXES_PARQUET, "one GeoParquet point (lon/lat) per photo, null where not located, with the reason"),
    RunFile(FIXES_CSV, "the same rows as CSV"),
))
TRACK = RunFolder("track", "gtauav track", SUMMARY_JSON, (
    RunFile(SUMMARY_JSON, "counts of map fixes, flow and predicted frames, jumps, speed"),
    RunFile(TRACK_CSV, "one row per processed frame: time, lat, lon, x, y, heading, source, uncertainty"),
    RunFile(TRACK_PARQUET, "the same rows as GeoParquet points (lon/lat)"),
    RunFile(TRACK_GPX, "the track for GPS tools"),
    RunFile(TRACK_GEOJSON, "the track as a line and points"),
), told_by=TRACK_CSV)
ABLATION = RunFolder("ablation bench", "gtauav bench ablation", SUMMARY_JSON, (
    RunFile(SUMMARY_JSON, "mean, spread and effect of every configuration against the baseline, with claims"),
    RunFile(GRID_JSON, "the grid, recipe and data it was begun on (a rerun resumes only the same grid)"),
    RunFile(RUNS + "/", "one training run and report per (configuration, seed)"),
    RunFile(RUNS_PARQUET, "one row per run: its configuration, seed, steps and figures"),
    RunFile(SUMMARY_MD, "the effects as a table"),
    RunFile(ABLATION_PNG, "the effects as a plot"),
))
DEMO = RunFolder("demo", "gtauav demo", SUMMARY_JSON, (
    RunFile(SUMMARY_JSON, "the demo's figures and config (a rerun with another config is refused)"),
))
RUN_FOLDERS = {"eval": EVAL_REPORT, "localize": LOCALIZE_REPORT, "index": INDEX, "fixes": FIXES, "track": TRACK,
               "ablation": ABLATION, "demo": DEMO}


def markdown_folders() -> str:
    """Every run folder's file table, as docs/formats.md holds them."""
    return "\n\n".join(f.markdown() for f in RUN_FOLDERS.values())


class Report:
    """A finished run folder of a kind, checked before it is read: ``Report(folder, FIXES)``.

    Args:
        folder: the folder.
        kind: its RunFolder.
        needs: files besides the marker that must be there.

    Raises:
        DatasetError: no such finished folder there (the marker or a needed file missing), naming the command
            that writes one.
    """

    def __init__(self, folder, kind: RunFolder, needs: tuple[str, ...] = ()):
        self.path, self.kind = Path(folder), kind
        missing = [n for n in (kind.marker, *needs) if not (self.path / n).is_file()]
        if missing:
            raise DatasetError(f"{self.path}: no finished `{kind.command}` {kind.kind} there ({', '.join(missing)} "
                               f"missing); run `{kind.command}` first")

    def __truediv__(self, name: str) -> Path:
        if name not in self.kind.names:
            raise ValueError(f"{name}: not a file of a {self.kind.kind} (tables/reports.py)")
        return self.path / name

    def record(self) -> dict:
        """The marker's JSON; a DatasetError naming it when it is not a JSON object."""
        path = self.path / self.kind.marker
        try:
            rec = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(f"{path}: not valid JSON ({exc}); rerun `{self.kind.command}`") from None
        if not isinstance(rec, dict):
            raise DatasetError(f"{path}: not a {self.kind.kind} record; rerun `{self.kind.command}`")
        return rec

    def table(self, name: str, columns: list[str] | None = None):
        """One of the folder's tables (tables/geoparquet.py read_table: the columns checked, named in errors)."""
        return read_table(self / name, columns, what=f"{self.kind.kind} table")
