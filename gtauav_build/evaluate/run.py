"""`gtauav eval`: choose queries and gallery, embed or load embeddings, score, report."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely
from tqdm import tqdm

from ..cluster.executor import SERIAL, Executor, SerialExecutor
from ..dataset import Dataset
from ..encode.shards import WORK_DIR as SHARDS_DIR  # an executor's embedding shards in the report folder, until merged
from ..encode.shards import remove_work
from ..encode.source import ModelSource
from ..errors import DatasetError, GtauavError, InputError, UsageError
from ..geo.crs import lonlat_by_map
from ..learn import EMBED_BATCH
from ..log import get_logger, progress_enabled
from ..tables.atomic import write_text_atomic
from ..tables.folders import refuse_output
from ..tables.geoparquet import write_table
from ..tables.labels import label_set
from ..tables.lock import locked
from ..tables.reports import METRICS_JSON, PER_QUERY, check_written
from . import metrics as M
from .embeddings import load_embeddings
from .report import write_report

log = get_logger("eval")


@dataclass
class EvalOptions:
    """What eval scores: the split ("all": every split), which pairs count, the gallery, where a query
    lies, SDM's scale, and which queries ("with-positive", as the protocol scores; localize also "all")."""
    split: str = "test"
    positives: str = "positive"  # or "positive+semipositive"
    gallery: str = "all"  # or "test-area"
    gallery_zooms: list[int] | None = None
    query_location: str = "footprint"  # or "camera"
    sdm_scale: float = 0.001
    accuracy_m: tuple = M.DEFAULT_ACCURACY_M
    examples: int = 6
    batch_size: int = EMBED_BATCH
    device: str | None = None
    precision: str = "auto"  # of the embedding (learn/step.py): auto is bf16 on GPUs that have it, fp32 on the CPU and for BatchNorm
    queries: str = "with-positive"

    def validate(self):
        """Refuse option values eval cannot use, with the flag named."""
        if self.precision not in ("auto", "fp32", "bf16", "fp16"):
            raise UsageError(f"--precision {self.precision!r}: choose auto, fp32, bf16 or fp16")
        label_set(self.positives, "--positives")
        if self.gallery not in ("all", "test-area"):
            raise UsageError(f"--gallery {self.gallery!r}: choose all or test-area")
        if self.query_location not in ("footprint", "camera"):
            raise UsageError(f"--query-location {self.query_location!r}: choose footprint or camera")
        if self.queries not in ("with-positive", "all"):
            raise UsageError(f"--queries {self.queries!r}: choose all or with-positive")


@dataclass
class EvalSet:
    """The queries and gallery tiles eval scores, with positives as gallery positions."""
    dataset: Path
    query_ids: np.ndarray
    query_rows: np.ndarray  # rows in queries.parquet
    query_xy: np.ndarray
    query_alt: np.ndarray
    query_images: np.ndarray
    tile_ids: np.ndarray
    tile_rows: np.ndarray
    tile_xy: np.ndarray
    tile_zoom: np.ndarray
    tile_paths: np.ndarray
    positives: list
    left_out: dict = field(default_factory=dict)
    all_query_ids: np.ndarray | None = None
    all_tile_ids: np.ndarray | None = None
    distance: object = None  # MapDistance for datasets of several maps


def select(dataset: Path | Dataset, opts: EvalOptions) -> EvalSet:
    """The gallery (``opts.gallery``, ``opts.gallery_zooms``) and the queries of ``opts.split`` with at
    least one ``opts.positives`` tile in it; the others are counted in ``left_out``."""
    ds = Dataset.of(dataset)
    man = ds.require("pairing")
    multi = ds.is_multi_map
    extra = ["map"] if multi else []
    q = ds.read("queries", ["query_id", "image", "split", "loc_x", "loc_y", "cam_x", "cam_y", "alt"] + extra)
    t = ds.read("tiles", ["tile_id", "zoom", "center_x", "center_y", "path"] + extra)
    p = ds.read("pairs", ["query_id", "tile_id", "label"])
    qid = np.asarray(q.column("query_id").to_pylist(), dtype=object).astype(str)
    tid = np.asarray(t.column("tile_id").to_pylist(), dtype=object).astype(str)
    zoom = t.column("zoom").to_numpy().astype(int)
    gxy = np.stack([t.column("center_x").to_numpy(), t.column("center_y").to_numpy()], -1)
    tmap = np.asarray(t.column("map").to_pylist(), dtype=object) if multi else None

    tile_rows = _gallery_rows(opts, man["pairing"].get("split", {}), zoom, gxy, tmap)
    pos = _gallery_positives(p, opts.positives, tid, tile_rows)
    keep, left = _queries_with_positive(ds.path, qid, np.asarray(q.column("split").to_pylist()), pos, opts)
    loc = ("loc_x", "loc_y") if opts.query_location == "footprint" else ("cam_x", "cam_y")
    qxy = np.stack([q.column(loc[0]).to_numpy(), q.column(loc[1]).to_numpy()], -1)[keep]
    distance = None
    if multi:  # maps in different CRSs: a query's distance to another map's tile is geodesic
        qmap = np.asarray(q.column("map").to_pylist(), dtype=object)[keep]
        distance = MapDistance(qxy, qmap, gxy[tile_rows], tmap[tile_rows], man)
    return EvalSet(
        dataset=ds.path,
        query_ids=qid[keep],
        query_rows=keep,
        query_xy=qxy,
        query_alt=q.column("alt").to_numpy()[keep],
        query_images=np.asarray(q.column("image").to_pylist())[keep],
        tile_ids=tid[tile_rows],
        tile_rows=tile_rows,
        tile_xy=gxy[tile_rows],
        tile_zoom=zoom[tile_rows],
        tile_paths=np.asarray(t.column("path").to_pylist())[tile_rows],
        positives=[np.asarray(pos.get(k, []), dtype=np.int64) for k in qid[keep]],
        left_out=left,
        all_query_ids=qid,
        all_tile_ids=tid,
        distance=distance,
    )


def _gallery_rows(opts: EvalOptions, split: dict, zoom, gxy, tmap) -> np.ndarray:
    """Rows of the tile table in the gallery: every tile, or those of the chosen levels, or (test-area)
    those of the test maps or centred in the test region."""
    gal = np.ones(len(zoom), bool)
    if opts.gallery_zooms is not None:
        gal &= np.isin(zoom, opts.gallery_zooms)
    if opts.gallery == "test-area" and split.get("test_maps"):
        gal &= np.isin(tmap, split["test_maps"])
    elif opts.gallery == "test-area":
        if not split.get("test_region_wkt"):
            raise UsageError("--gallery test-area needs a dataset paired with --split cross-area")
        region = shapely.from_wkt(split["test_region_wkt"])
        gal &= shapely.contains_xy(region, gxy[:, 0], gxy[:, 1])
    if not gal.any():
        raise UsageError("the gallery is empty with these --gallery/--gallery-zooms options")
    return np.flatnonzero(gal)


def _gallery_positives(pairs, positives: str, tile_ids, tile_rows) -> dict[str, list[int]]:
    """Each query's positives (``positives``: positive, or positive+semipositive) as gallery positions."""
    labels = label_set(positives, "--positives")
    tile_pos = np.full(len(tile_ids), -1)
    tile_pos[tile_rows] = np.arange(len(tile_rows))
    tile_index = {k: i for i, k in enumerate(tile_ids)}
    pos: dict[str, list] = {}
    for qq, tt, lab in zip(pairs.column("query_id").to_pylist(), pairs.column("tile_id").to_pylist(),
                           pairs.column("label").to_pylist()):
        if lab in labels:
            g = tile_pos[tile_index[tt]]
            if g >= 0:
                pos.setdefault(qq, []).append(g)
    return pos


def _queries_with_positive(dataset: Path, qid, split, pos: dict, opts: EvalOptions) -> tuple[np.ndarray, dict]:
    """Rows of the split's queries (every split's for "all") that have a positive in the gallery (every
    one of them with ``opts.queries`` "all"), and how many were left out."""
    in_split = np.arange(len(split)) if opts.split == "all" else np.flatnonzero(split == opts.split)
    splits = sorted(set(split.tolist()))
    if not len(in_split):
        raise DatasetError(f"{dataset}: the {opts.split!r} split has no query (splits: {', '.join(splits)}); "
                           "pass --queries-from all to score every query, or pair with --test-fraction 1")
    if opts.queries == "all":
        return in_split.astype(np.int64), {}
    keep = np.array([i for i in in_split if qid[i] in pos], dtype=np.int64)
    if not len(keep):
        other = "" if opts.split == "all" else "; --queries-from all scores the queries of every split"
        raise DatasetError(f"{dataset}: no {opts.split} query has a {opts.positives} pair in this gallery "
                           f"({len(in_split)} without one){other}; check --gallery-zooms and the tiled levels")
    return keep, {"no positive in the gallery": int(len(in_split) - len(keep))}


class MapDistance:
    """Distances for a dataset of several maps: planar within a map (its own CRS, as pairs.distance),
    geodesic on the WGS 84 ellipsoid between maps (pyproj.Geod), for the top lists only."""

    def __init__(self, qxy, qmap, gxy, gmap, manifest: dict):
        from pyproj import Geod

        self.qxy, self.gxy = qxy, gxy
        maps = manifest["tiles"]["maps"]
        number = {name: k for k, name in enumerate(maps)}
        self.qm = np.array([number[m] for m in qmap])
        self.gm = np.array([number[m] for m in gmap])
        crs_of = {name: m["crs_wkt"] for name, m in maps.items()}
        # every point's lon/lat once: the top lists only need the geodesic between maps
        self.qll, self.gll = lonlat_by_map(qxy, qmap, crs_of), lonlat_by_map(gxy, gmap, crs_of)
        self.geod = Geod(ellps="WGS84")

    def __call__(self, top: np.ndarray) -> np.ndarray:
        """Query-to-tile distances (metres) for each query's ranked tiles ``top`` (n, k)."""
        g = self.gxy[top]
        d = np.hypot(g[..., 0] - self.qxy[:, None, 0], g[..., 1] - self.qxy[:, None, 1])
        other = self.gm[top] != self.qm[:, None]
        if other.any():
            qi = np.broadcast_to(np.arange(len(top))[:, None], top.shape)[other]
            gi = top[other]
            _, _, d[other] = self.geod.inv(self.qll[qi, 0], self.qll[qi, 1], self.gll[gi, 0], self.gll[gi, 1])
        return d


def altitude_bands(alt: np.ndarray, width: float = 100.0) -> list[tuple[float, float]]:
    """Bands of ``width`` metres that cover the queries' altitudes (report's by-altitude table)."""
    lo = np.floor(alt.min() / width) * width
    hi = np.ceil(alt.max() / width + 1e-9) * width
    edges = np.arange(lo, hi + width / 2, width)
    return [(float(a), float(b)) for a, b in zip(edges[:-1], edges[1:])]


@dataclass
class Ranked:
    """An evaluation set ranked by one model: what eval scores and localize refines."""

    es: EvalSet
    per: M.PerQuery
    source: dict  # what produced the embeddings (report's "model" section)
    seconds_embed: float

    @property
    def gallery_size(self) -> int:
        """The number of gallery tiles."""
        return len(self.es.tile_ids)


def rank(dataset: Path, opts: EvalOptions, embeddings: Path | None = None, checkpoint: Path | None = None,
         model=None, top_n: int | None = None, executor: Executor = SERIAL, work: Path | None = None) -> Ranked:
    """Select queries and gallery, embed (or load embeddings) and rank the gallery for every query.

    Args:
        dataset: the paired dataset.
        opts: which queries and gallery, and how to embed.
        embeddings: a folder of precomputed embeddings; or give ``checkpoint`` or ``model``.
        checkpoint: a `gtauav train` checkpoint.
        model: an Encoder in memory.
        top_n: the best tiles kept per query (at least what the report's metrics read).
        executor: embed on this cluster/executor.py Executor (--dask), in shards kept in ``work`` until merged.
        work: the shards' folder.

    Returns:
        Ranked: the EvalSet, the PerQuery results and what produced the embeddings.
    """
    source = ModelSource.one_of(checkpoint, embeddings, model)
    return rank_set(select(dataset, opts), opts, source, top_n, executor, work)


def rank_set(es: EvalSet, opts: EvalOptions, source: ModelSource, top_n: int | None = None,
             executor: Executor = SERIAL, work: Path | None = None) -> Ranked:
    """:func:`rank` of an evaluation set already selected.

    Args:
        es: the EvalSet.
        opts: as :func:`rank`.
        source: the model or the embeddings folder.
        top_n, executor, work: as :func:`rank`.

    Returns:
        Ranked.
    """
    t0 = time.perf_counter()
    if source.embeddings is not None:
        qe = load_embeddings(source.embeddings, "queries", es.all_query_ids)[es.query_rows]
        ge = load_embeddings(source.embeddings, "gallery", es.all_tile_ids)[es.tile_rows]
        if qe.shape[1] != ge.shape[1]:
            raise DatasetError(f"{source.embeddings}: query embeddings are {qe.shape[1]}-d but gallery ones "
                               f"{ge.shape[1]}-d")
        record = {"embeddings": str(source.embeddings)}
    else:
        require_images(es)  # before any model is built or loaded
        qe, ge, info = _embed_set(es, source, opts, executor, work)
        record = {"checkpoint": str(source.checkpoint), **info} if source.checkpoint else {"untrained": True, **info}
    t_embed = time.perf_counter() - t0

    bar = tqdm(total=len(qe), desc="scoring", unit="query", disable=not progress_enabled(), leave=False)
    n = max(M.TOP_N, *M.DEFAULT_SDM_KS, *M.DEFAULT_DIS_KS, top_n or 0)
    per = M.rank_queries(None, es.positives, es.query_xy, es.tile_xy, query_emb=qe, gallery_emb=ge,
                         top_n=n, progress=bar.update, distance=es.distance, allow_no_positive=opts.queries == "all")
    bar.close()
    return Ranked(es, per, record, t_embed)


def _embed_set(es: EvalSet, source: ModelSource, opts: EvalOptions, executor: Executor, work: Path | None):
    """The queries' and the gallery's embeddings (encode/embed.py) and the model's record for the report."""
    from ..encode.embed import embed  # torch: only when a model is scored

    model, info = source.resolve()
    ds = Dataset(es.dataset)
    views = (("drone", [ds.image(n) for n in es.query_images]), ("satellite", [ds.tile_image(p) for p in es.tile_paths]))
    with tqdm(total=sum(len(p) for _, p in views), desc="embedding", unit="img", disable=not progress_enabled(),
              leave=False) as bar:
        qe, ge = [embed(model, paths, view, executor, opts.batch_size, opts.device, opts.precision, source.checkpoint,
                        work, bar.update) for view, paths in views]
    if not isinstance(executor, SerialExecutor):
        remove_work(work)
    return qe, ge, info


def require_images(es: EvalSet) -> None:
    """Every query's drone image is in DATASET/drone/images; else one line saying how to put them there."""
    ds = Dataset(es.dataset)
    missing = [str(ds.image(n)) for n in es.query_images if not ds.image(n).is_file()]
    if missing:
        raise InputError(
            f"{len(missing)} of {len(es.query_images)} drone image(s) missing from {ds.drone_images}, e.g. "
            f"{', '.join(missing[:3])}; for photos, put them there (`gtauav poses from-images PHOTOS --out P.csv "
            f"--dataset {ds.path}` links them), for synthetic views run `gtauav render {ds.path} --mosaic MOSAIC "
            "--poses P.csv`")


@locked("out", reads=("dataset",))
def evaluate(
    dataset: Path,
    out: Path,
    opts: EvalOptions,
    embeddings: Path | None = None,
    checkpoint: Path | None = None,
    overwrite: bool = False,
    model=None,
    executor: Executor = SERIAL,
) -> dict:
    """`gtauav eval`: score one source of embeddings on a dataset, with a report.

    Args:
        dataset: the paired dataset; a reader lock is held on it.
        out: the report folder (metrics.json, report.md, per_query.parquet, plots/); its own lock is held.
        opts: the EvalOptions.
        embeddings: a folder of precomputed embeddings; or
        checkpoint: a `gtauav train` checkpoint; or
        model: an Encoder built in memory (e.g. a pretrained backbone scored zero-shot).
        overwrite: replace a report in ``out``.
        executor: embed on this cluster/executor.py Executor (--dask), shards in OUT/.embedding until merged.

    Returns:
        metrics.json's content.

    Raises:
        UsageError, DatasetError, InputError: one line naming the option, file or what the data lacks.
    """
    opts.validate()
    out = Path(out)
    Dataset.of(dataset).refuse_as_output(out)
    refuse_output(out, "report")
    if (out / METRICS_JSON).exists() and not overwrite:
        raise DatasetError(f"{out / METRICS_JSON} exists; pass --overwrite to replace the report")
    t0 = time.perf_counter()
    ranked = rank(dataset, opts, embeddings=embeddings, checkpoint=checkpoint, model=model, executor=executor,
                  work=out / SHARDS_DIR)
    es, per, ge_count, source, t_embed = ranked.es, ranked.per, ranked.gallery_size, ranked.source, ranked.seconds_embed
    overall, bands, by_zoom, (curve_m, curve) = _breakdowns(es, per, ge_count, opts)
    result = {
        "dataset": str(dataset),
        "dataset_manifest_sha1": hashlib.sha1(Dataset.of(dataset).manifest_path.read_bytes()).hexdigest(),
        "model": source,
        "settings": {
            "split": opts.split, "positives": opts.positives, "gallery": opts.gallery,
            "gallery_zooms": opts.gallery_zooms, "query_location": opts.query_location,
            "sdm_scale_per_m": opts.sdm_scale, "tie_rule": "pessimistic (non-positives first)",
            "recall@1%_k": M.one_percent_k(ge_count),
        },
        "queries_left_out": es.left_out,
        "metrics": overall,
        "by_altitude": bands,
        "by_top1_zoom": by_zoom,
        "accuracy_curve": {"metres": curve_m.tolist(), "accuracy": curve},
        "seconds": {"embed": t_embed, "total": time.perf_counter() - t0},
    }
    out.mkdir(parents=True, exist_ok=True)
    # metrics.json is the report's commit marker, written last: it goes first (once the new report is
    # computed), so an interrupted --overwrite never leaves one model's metrics beside another's tables
    (out / METRICS_JSON).unlink(missing_ok=True)
    if (out / PER_QUERY).exists():
        log.info(f"{out}: replacing the report there (an earlier one, or one that was interrupted)")
    _write_per_query(out / PER_QUERY, es, per)
    write_report(out, result, es, per, opts)
    write_text_atomic(out / METRICS_JSON, json.dumps(result, indent=2) + "\n")
    return result


def _breakdowns(es: EvalSet, per, gallery_size: int, opts: EvalOptions):
    """The metrics overall, by altitude band (100 m), by the top-1 tile's level, and the accuracy curve
    (share of queries whose top-1 tile lies within m metres)."""
    kw = dict(sdm_scale=opts.sdm_scale, accuracy_m=opts.accuracy_m)
    overall = M.summarize(per, gallery_size, **kw)
    bands = []
    for lo, hi in altitude_bands(es.query_alt):
        sel = (es.query_alt >= lo) & (es.query_alt < hi)
        if sel.any():
            bands.append({"altitude_m": [lo, hi], **M.summarize(per, gallery_size, mask=sel, **kw)})
    top1_zoom = es.tile_zoom[per.top[:, 0]]
    by_zoom = [{"zoom": int(z), **M.summarize(per, gallery_size, mask=top1_zoom == z, **kw)}
               for z in np.unique(top1_zoom)]
    curve_m = np.linspace(0, max(1.0, float(np.percentile(per.top_dist[:, 0], 95)) * 1.2), 101)
    curve = [float(np.mean(per.top_dist[:, 0] <= m)) for m in curve_m]
    return overall, bands, by_zoom, (curve_m, curve)


def _write_per_query(path: Path, es: EvalSet, per) -> None:
    n = per.top.shape[1]
    top10 = min(10, n)
    write_table(path, {
        "query_id": es.query_ids,
        "alt": es.query_alt,
        "first_positive_rank": per.first_rank + 1,  # 1-based for people
        "ap": per.ap,
        "top_tile_ids": pa.array([list(es.tile_ids[r[:top10]]) for r in per.top], type=pa.list_(pa.string())),
        "top_scores": pa.array([r[:top10].tolist() for r in per.top_scores], type=pa.list_(pa.float32())),
        "top_distances_m": pa.array([r[:top10].tolist() for r in per.top_dist], type=pa.list_(pa.float64())),
        "top_is_positive": pa.array([r[:top10].tolist() for r in per.top_positive], type=pa.list_(pa.bool_())),
        "top1_distance_m": per.top_dist[:, 0],
    })
    check_written(path)


def quick_metrics(dataset: Path, model, device) -> dict:
    """Test-split headline metrics of an in-memory model, for training's per-epoch log.

    Args:
        dataset: the paired dataset.
        model: the Encoder (left in eval mode).
        device: the torch device.

    Returns:
        The headline metrics; {"error": why} when the split cannot be scored (training logs it and counts it in
        its record).
    """
    opts = EvalOptions(device=str(device))
    try:
        es = select(dataset, opts)
    except GtauavError as exc:
        return {"error": str(exc)}
    r = rank_set(es, opts, ModelSource(model=model))
    return {k: v for k, v in M.summarize(r.per, r.gallery_size).items() if k in ("recall@1", "recall@5", "ap", "sdm@3", "dis@1")}
