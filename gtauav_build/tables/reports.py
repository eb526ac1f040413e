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

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import DatasetError
from .format import F32, F64, I16, I32, I64, STR, Columns, OpenColumns, TableFormat, format_markdown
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
LAST_PT = "last.pt"
BEST_PT = "best.pt"
TRAIN_LOG = "log.jsonl"
MINED = "mined.npz"


BOOL, WKB = pa.bool_(), pa.binary()
F64_LIST, F32_LIST, STR_LIST, BOOL_LIST = pa.list_(F64), pa.list_(F32), pa.list_(STR), pa.list_(BOOL)
SEVERAL_MAPS = "only in datasets of several maps"

# The report tables' columns (what each writer writes; Report.table checks a file against them on reading).
PER_QUERY_TABLE = TableFormat(PER_QUERY, (
    Columns("query_id", STR, "the query"),
    Columns("alt", F64, "its altitude (m)"),
    Columns("first_positive_rank", I64, "1-based rank of its first positive tile"),
    Columns("ap", F64, "its average precision"),
    Columns("top_tile_ids", STR_LIST, "the 10 best tiles, best first"),
    Columns("top_scores", F32_LIST, "their cosine similarities"),
    Columns("top_distances_m", F64_LIST, "metres from each to the query's reference point"),
    Columns("top_is_positive", BOOL_LIST, "whether each is a positive"),
    Columns("top1_distance_m", F64, "metres from the top-1 tile to the query (Dis@1 per query)"),
))
EVIDENCE_COLUMNS = (  # matching/evidence.py: what backs a fix
    Columns("confidence", STR, "`confirmed` (a second tile agrees) or `distinct` (twice any other place's inliers); "
                               "null when not localized"),
    Columns("agreeing_tiles", I32, "other candidate tiles whose match puts the view at the same place"),
    Columns("rival_inliers", I32, "the most inliers of a match that puts the view elsewhere (0: none)"),
    Columns("margin", F64, "inliers over max(rival_inliers, a first-pass seed's need - 1); at least 2 for `distinct`"),
    Columns("inlier_spread", F64, "the share of the view the inliers' convex hull covers (at least 0.10)"),
)
LOCALIZED_TABLE = TableFormat(LOCALIZED, (
    Columns("query_id", STR, "the query"),
    Columns("map", STR, "the estimate's map", SEVERAL_MAPS),
    Columns("localized, fallback", BOOL, "whether a tile match gave the position; fallback = not localized"),
    Columns("x, y", F64, "estimate in metres of the chosen tile's map CRS (fallback: top-1 tile centre)"),
    Columns("lon, lat", F64, "the same in WGS 84 (null in a local metric frame)"),
    Columns("tile_id", STR, "the chosen tile (fallback: the top-1)"),
    Columns("tile_rank", I32, "its 1-based retrieval rank"),
    Columns("inliers", I32, "inliers of the fit"),
    Columns("matcher", STR, "the matcher that placed it: with --matcher auto, the cascade's member (null when not "
                            "localized)"),
    Columns("method", STR, "`homography` or `pnp` (null when not localized)"),
    Columns("pnp_inliers", I32, "PnP's inliers (0 without --dem)"),
    Columns("matches", I32, "correspondences after the ratio test"),
    Columns("true_x, true_y", F64, "the query's reference point (footprint centre or camera point)"),
    Columns("error_m", F64, "metres from the estimate to the truth (geodesic when they lie in different maps)"),
    Columns("retrieval_error_m", F64, "metres from the top-1 tile centre to the truth (eval's Dis@1 per query)"),
    Columns("top1_positive", BOOL, "whether the top-1 tile is a positive"),
    Columns("positive_in_top_k", BOOL, "whether any of the K tiles tried is a positive (false for a query without "
                                       "any)"),
    Columns("alt", F64, "the query's altitude"),
    Columns("reason", STR, "why the query was not localized (null when it was)"),
    Columns("seconds", F64, "time spent on the query in its worker"),
    *EVIDENCE_COLUMNS,
    Columns("image_to_ground", F64_LIST, "G row-major (9 values): camera-model pixel-edge coordinates -> metres"),
    Columns("heading_deg, roll_deg, pitch_deg", F64, "the camera attitude the chosen match implies (roll and "
                                                     "pitch need intrinsics)"),
    Columns("camera_x, camera_y, camera_height_m", F64, "the camera's position the match implies (needs "
            "intrinsics): height above the ground plane, or with PnP above the DEM under it"),
    Columns("camera_z", F64, "with PnP: the camera's height in the DEM's datum"),
    Columns("camera_error_m", F64, "the camera's 3D error against its pose: PnP's (x, y, z) against (cam_x, cam_y, "
            "cam_z); a homography's (x, y, height) against the height above the ground under the camera"),
    Columns("pose_yaw", F64, "the pose metadata's yaw"),
    Columns("heading_gap_deg", F64, "its distance to heading_deg"),
    Columns("heading_disagrees", BOOL, "whether that gap exceeds 30 degrees"),
), geometry=Columns("position", WKB, "the estimate, a point in the dataset's CRS (lon/lat in a dataset of "
                                     "several maps)"))
FIXES_TABLE = TableFormat(FIXES_PARQUET, (
    Columns("image", STR, "the photo's file"),
    Columns("localized", BOOL, "whether a tile match placed it"),
    Columns("lat, lon", F64, "WGS 84 (null where not located, or in a local metric frame)"),
    Columns("x, y", F64, "metres in the map's CRS"),
    Columns("map", STR, "the map it was placed on (null in a dataset of one map)"),
    Columns("heading_deg, roll_deg, pitch_deg", F64, "the camera's attitude the match implies"),
    Columns("height_m", F64, "the height above the ground it was matched at"),
    Columns("inliers", I64, "inliers of the fit"),
    Columns("matcher", STR, "the matcher that placed it: with --matcher auto, the cascade's member (null when not "
                            "located)"),
    Columns("tile_id", STR, "the chosen tile"),
    Columns("tile_rank", I64, "its 1-based retrieval rank"),
    Columns("search", STR, "where it searched: the whole gallery, near --near, near the previous fix"),
    Columns("height_source, attitude_source", STR, "where the height and the attitude came from (EXIF, XMP, "
                                                   "--altitude, ...)"),
    Columns("reason", STR, "why it was not located (null when it was)"),
    Columns("seconds", F64, "time spent on it"),
    *EVIDENCE_COLUMNS,
    Columns("candidates", STR_LIST, "the tiles tried, in rank order (not in the CSV)"),
    Columns("image_to_ground", F64_LIST, "the chosen match's 3 x 3, row-major (not in the CSV)"),
), geometry=Columns("position", WKB, "a point in lon/lat (the map's metres in a local frame), null where not "
                                     "located"))
TRACK_TABLE = TableFormat(TRACK_PARQUET, (
    Columns("frame", I64, "the frame's number in the video"),
    Columns("time_s", F64, "seconds from the video's start"),
    Columns("lat, lon", F64, "WGS 84 (null in a local metric frame)"),
    Columns("x, y", F64, "metres in the map's CRS"),
    Columns("heading_deg", F64, "from the frame's image-to-ground map"),
    Columns("source", STR, "map, flow, or none (only the held velocity predicted it)"),
    Columns("uncertainty_m", F64, "the position's 90% radius, metres (locate/trajectory.py)"),
    Columns("inliers", I64, "of a map fix"),
    Columns("jump", BOOL, "the step moved farther than 40 m/s allows, plus the frame's 90% radius"),
    Columns("reason", STR, "why a keyframe's fix was refused"),
), geometry=Columns("position", WKB, "a point in lon/lat (the map's metres in a local frame)"))
INDEX_TILES_TABLE = TableFormat(INDEX_TILES, (
    Columns("tile_id", STR, "the dataset's tile id"),
    Columns("zoom", I16, "its level"),
    Columns("path", STR, "its image, relative to the dataset"),
    Columns("minx, miny, maxx, maxy", F64, "its ground bounds, metres of its map's CRS"),
    Columns("center_x, center_y", F64, "their centre"),
    Columns("map", STR, "its map", when=SEVERAL_MAPS),
))
RUNS_TABLE = TableFormat(RUNS_PARQUET, (
    Columns("config", STR, "the configuration: `baseline` or `factor=value`"),
    Columns("seed", I64, "the run's seed"),
    Columns("epochs", I64, "epochs it trained (whole epochs nearest the step budget)"),
    Columns("steps", I64, "optimizer steps they took"),
    Columns("train_seconds", F64, "seconds of training"),
    Columns("wall_seconds", F64, "seconds of training and evaluation"),
    Columns("images_per_s", F64, "training's mean rate"),
), open=OpenColumns("*factor*, *figure*", (STR, I64, F64, BOOL), "each training option a configuration sets "
                    "(null in runs that keep the recipe's), then each scalar figure of the run's evaluation "
                    "(its metrics.json: `recall@1`, `ap`, `sdm@3`, `dis@1`, ...; with --holdout, the same prefixed "
                    "`holdout_` for the held-out queries)"))
REPORT_TABLES = {t.file: t for t in (PER_QUERY_TABLE, LOCALIZED_TABLE, FIXES_TABLE, TRACK_TABLE, INDEX_TILES_TABLE,
                                     RUNS_TABLE)}


@dataclass(frozen=True)
class RunFile:
    """One file (or folder, ending in /) of a run folder and what it holds."""

    name: str
    meaning: str


@dataclass(frozen=True)
class RunFolder:
    """A kind of folder a command writes: its files and the one committed last (``marker``: a folder without it
    is unfinished)."""

    kind: str
    command: str
    marker: str
    files: tuple[RunFile, ...]

    @property
    def names(self) -> tuple[str, ...]:
        """The folder's file names."""
        return tuple(f.name.rstrip("/") for f in self.files)

    def markdown(self) -> str:
        """The folder's file table as docs/formats.md holds it."""
        rows = [f"### {self.kind} (`{self.command}`)", "", "| file | holds |", "|---|---|"]
        for f in self.files:
            rows.append(f"| {f.name} | {f.meaning}{' (written last)' if f.name == self.marker else ''} |")
        for f in self.files:
            if f.name in REPORT_TABLES:
                rows += ["", f"{f.name}:", "", format_markdown(REPORT_TABLES[f.name])]
        return "\n".join(rows)


EVAL_REPORT = RunFolder("evaluation report", "gtauav eval", METRICS_JSON, (
    RunFile(METRICS_JSON, "every figure: Recall@K, AP, SDM@K, Dis@K, the settings and the data's fingerprints "
                          "(docs/metrics.md)"),
    RunFile(REPORT_MD, "the figures as a page"),
    RunFile(PER_QUERY, "one row per scored query: its rank of the first positive, AP, distances"),
    RunFile(PLOTS + "/", "recall curve and retrieval examples"),
))
LOCALIZE_REPORT = RunFolder("localization report", "gtauav localize", METRICS_JSON, (
    RunFile(METRICS_JSON, "the localization's figures and settings (docs/localization.md)"),
    RunFile(REPORT_MD, "the figures as a page"),
    RunFile(LOCALIZED, "one GeoParquet point per query: the position, the tile matched, inliers, the reason "
                       "when refused"),
    RunFile(PLOTS + "/", "error plots"),
))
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
))
ABLATION = RunFolder("ablation bench", "gtauav bench ablation", SUMMARY_JSON, (
    RunFile(SUMMARY_JSON, "mean, spread and effect of every configuration against the baseline, with claims"),
    RunFile(GRID_JSON, "the grid, recipe and data it was begun on (a rerun resumes only the same grid)"),
    RunFile(RUNS + "/", "one training run and report per (configuration, seed); with --holdout, its report on the held-out "
            "queries in eval-holdout/"),
    RunFile(RUNS_PARQUET, "one row per run: its configuration, seed, steps and figures"),
    RunFile(SUMMARY_MD, "the effects as a table"),
    RunFile(ABLATION_PNG, "the effects as a plot"),
))
DEMO = RunFolder("demo", "gtauav demo", SUMMARY_JSON, (
    RunFile(SUMMARY_JSON, "the demo's figures and config (a rerun with another config is refused)"),
))
TRAINING_RUN = RunFolder("training run", "gtauav train", LAST_PT, (
    RunFile(LAST_PT, "the model with the optimizer's and the scheduler's state after the last epoch (`--resume` "
                     "goes on from it)"),
    RunFile(BEST_PT, "the model of the best epoch: by the evaluation's R@1, or by the loss without one"),
    RunFile(TRAIN_LOG, "one JSON line per epoch: loss, images/s, the evaluation's figures"),
    RunFile(MINED, "with --sampler mined: the last epoch's hard tiles and the digest of the weights that mined "
                   "them (a resume with other weights is refused)"),
))
RUN_FOLDERS = {"eval": EVAL_REPORT, "localize": LOCALIZE_REPORT, "index": INDEX, "fixes": FIXES, "track": TRACK,
               "ablation": ABLATION, "demo": DEMO, "training": TRAINING_RUN}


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

    def table(self, name: str, columns: tuple[str, ...] | list[str] = (), fix: str | None = None) -> pa.Table:
        """One of the folder's tables, its declared columns checked for their types.

        Args:
            name: the table's file name.
            columns: columns that must be there (tables/geoparquet.py read_table).
            fix: what the error tells the user to do (None: rerun the command that writes the folder).

        Raises:
            DatasetError: a declared column of another type, naming it and the fix (a missing one: read_table's error).
        """
        table = read_table(self / name, columns, what=f"{self.kind.kind} table")
        fmt = REPORT_TABLES.get(name)
        if fmt is not None:
            wrong = declared_mismatch(table.schema, fmt)
            if wrong:
                raise DatasetError(f"{self / name}: {wrong}; {fix or f'rerun `{self.kind.command}`'}")
        return table


def declared_mismatch(schema: pa.Schema, fmt: TableFormat, complete: bool = False) -> str | None:
    """What in ``schema`` differs from the declared format, in words, or None.

    Args:
        schema: the file's schema.
        fmt: its declared TableFormat.
        complete: a table just written: a column the format lacks, or a required one missing, counts too
            (else only a declared column of another type does; a format with open columns takes any other
            column of their types, and refuses one of another type either way).
    """
    fields = fmt.fields()
    geometry = fmt.geometry.names if fmt.geometry is not None else None
    typed = [f"column {f.name} is {f.type}, the format says {fields[f.name].type}" for f in schema
             if f.name in fields and f.type != fields[f.name].type]
    if fmt.open is not None:  # the columns named by rule: any name, one of their types
        typed += [f"column {f.name} is {f.type}, the format's {fmt.open.names} take "
                  f"{', '.join(str(t) for t in fmt.open.types)}" for f in schema
                  if f.name not in fields and f.name != geometry and f.type not in fmt.open.types]
    elif complete:
        typed += [f"column {n} is not in the format (tables/reports.py)" for n in schema.names
                  if n not in fields and n != geometry]
    if complete:
        typed += [f"column {n} is missing" for n in fmt.required() if n not in schema.names]
    return "; ".join(typed) or None


def check_written(path: Path) -> None:
    """A report table just written holds exactly its declared columns and types (REPORT_TABLES); a ValueError
    otherwise, which is a bug in its writer, not bad input."""
    wrong = declared_mismatch(pq.read_schema(path), REPORT_TABLES[Path(path).name], complete=True)
    if wrong:
        raise ValueError(f"{path}: {wrong}")
