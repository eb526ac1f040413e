"""`gtauav localize`: refine retrieval to a position in metres by matching each drone view
against its top-K retrieved tiles.

The ranking is eval's own (evaluate.run.rank). Per query, every one of the
top-K tiles is matched (matching/match.py) and turned into a position through
the tile's georeferencing (matching/estimate.py); the accepted match with the
most inliers wins. A query with no accepted match is reported as not
localized, its position falling back to the top-1 tile centre, flagged.
Tile features are computed once per tile and cached (LRU) in each worker;
queries go to a process pool (or a Dask cluster, --dask) in chunks sorted by
their top-1 tile so that a worker meets the same tiles again.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
import uuid
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely
from tqdm import tqdm

from ..cluster.cache import cached
from ..cluster.executor import SERIAL
from ..cluster.pools import open_executor
from ..cores import default_workers, usable_cores
from ..dataset import Dataset
from ..errors import DatasetError, InputError, UsageError
from ..evaluate.run import SHARDS_DIR, EvalOptions, altitude_bands, rank
from ..geo.crs import ground_distance, lonlat_by_map
from ..log import get_logger, progress_enabled
from ..memory import give_back_freed
from ..tables.atomic import write_text_atomic
from ..tables.folders import refuse_output
from ..tables.geoparquet import write_table
from ..tables.images import header_size
from ..tables.lock import locked
from ..tables.reports import LOCALIZED, LOCALIZED_TABLE, METRICS_JSON, check_written
from ..tiles.maps import lonlat_wkt
from .estimate import HEADING_TOLERANCE, Attitude, QueryCamera, attitude_from, heading_gap, locate
from .evidence import Evidence, Place, evidence_columns, footprint_side, inlier_spread, weigh
from .match import Detector, DroneView, FeatureCache, Matching, MatchOptions, fit_view, read_gray, rematch, sharpen
from .pnp import TerrainSource, pnp_estimate
from .registry import spec_of
from .report import write_report

log = get_logger("localize")

ACCURACY_M = (1, 5, 10, 25, 50)
WRONG_M = 20.0  # a fix farther than this from the truth is a wrong one (the confidence labels' check)
CAMERA_ACCURACY_M = (1, 2, 5, 10)  # the camera's 3D error (#26: within 2 m with PnP)
CHUNK = 16  # queries per pool task
SEEDS = 3  # the first pass's strongest matches of a query that the second pass refines
# a match with this many times --min-inliers is strong: the flipped heading is not tried (a wrong heading's match on
# a view that looks alike turned round, a grid of blocks, held 48-77 inliers; true ones 150-470: bench_real_flight)
STRONG = 3


@dataclass
class LocalizeOptions:
    """`gtauav localize`'s settings: top-K, the ranking (eval's options), matching, workers."""
    top_k: int = 20  # as cli/options.py TOP_K
    # split, which queries (every one by default: a query without a positive is localized and measured too),
    # gallery, query location, embedding batch
    ranking: EvalOptions = field(default_factory=lambda: EvalOptions(queries="all"))
    match: MatchOptions = field(default_factory=MatchOptions)
    workers: int | None = None  # None: one per free core (at most 8)
    cache_tiles: int = 4096  # tile feature sets kept per worker
    dem: Path | None = None  # lift tile pixels onto this DEM/DSM and solve the camera's pose (matching/pnp.py)

    def validate(self) -> None:
        """Refuse option values localize cannot use, with the flag named."""
        self.ranking.validate()
        self.match.validate()
        if self.top_k < 1:
            raise UsageError(f"--top-k {self.top_k}: must be at least 1")
        if self.workers is not None and self.workers < 1:
            raise UsageError(f"--workers {self.workers}: must be at least 1")


@dataclass
class Candidate:
    """One retrieved tile of a query: its rank, image and ground bounds."""
    rank: int  # 1-based retrieval rank
    path: str
    bounds: tuple[float, float, float, float]


@dataclass
class QueryJob:
    """One query's work for a worker: its image, camera and retrieved tiles."""
    index: int
    image: str
    camera: QueryCamera
    candidates: list[Candidate]


@dataclass
class QueryResult:
    """One query's outcome: the position, the chosen tile and its inliers, or the reason it was not localized."""
    index: int
    localized: bool
    xy: tuple[float, float] | None
    chosen: int  # index into the candidates; -1 when not localized
    inliers: int
    matches: int
    reason: str | None
    kind: str | None  # short reason class for the report's counts
    seconds: float
    image_to_ground: list[float] | None
    attitude: Attitude | None = None  # what the chosen match says of the camera (heading; roll, pitch, position)
    method: str = "homography"  # or "pnp": the estimate came from PnP on the DEM
    pnp_inliers: int = 0
    pnp_reason: str | None = None  # with --dem, why PnP gave nothing (the homography's estimate stands)
    evidence: Evidence | None = None  # what backs the chosen match (matching/evidence.py); on a refusal too
    matcher: str | None = None  # the matcher that placed it (a cascade's member)


@dataclass(frozen=True)
class MatchChunk:
    """Queries for one task, with what a worker needs to match them; ``run`` keys the worker's tile cache to
    this localize run (a cache from another run could hold other tiles under the same paths)."""

    jobs: tuple
    where: str
    match: MatchOptions
    cache_tiles: int
    run: str
    terrain: TerrainSource | None = None
    threads: int | None = None  # torch threads of a learned matcher in this worker (the cores shared out)

    def label(self) -> str:
        """How an error names it."""
        return f"localizing queries {self.jobs[0].image}..{self.jobs[-1].image}"


def match_chunk(chunk: MatchChunk) -> tuple[list[QueryResult], tuple[str, int, int]]:
    """Results of a chunk, and the worker thread's (id, cumulative tile-cache hits, misses).

    Args:
        chunk: the MatchChunk.

    Returns:
        (results, (worker id, hits, misses)).
    """
    def start():
        return chunk.run, Matching(chunk.match, chunk.threads, chunk.cache_tiles)

    # one set of detectors and tile caches per worker thread, replaced when another run's chunk arrives
    _, matching = cached("localize", start, lambda kept: kept[0] == chunk.run)
    terrain = None if chunk.terrain is None else chunk.terrain.terrain()
    out = [localize_query(job, matching, chunk.where, terrain) for job in chunk.jobs]
    return out, (f"{os.getpid()}-{threading.get_ident()}", matching.hits, matching.misses)


# the query itself cannot be matched: another matcher of a cascade would not do better
UNMATCHABLE = ("drone image missing", "drone image unreadable", "no attitude")


def localize_query(job: QueryJob, matching: Matching, where: str, terrain=None, trust: bool = True) -> QueryResult:
    """``localize_one`` with each matcher of ``matching`` in turn (one, or a cascade's members), until one places
    the query.

    Args:
        job: the query's image, camera and candidates.
        matching: the matchers and their tile caches (match.Matching).
        where: 'footprint' or 'camera'.
        terrain: a DEM for PnP (localize --dem).
        trust: refuse a match the evidence does not back (localize_one).

    Returns:
        The first member's result that places the query (``matcher`` names it); else a refusal naming each
        member's reason.
    """
    tried = []
    for det, cache in matching.stages:
        r = localize_one(job, det, cache, where, terrain, trust)
        r.seconds += tried[-1].seconds if tried else 0.0  # a refusal's time counts toward the next
        if r.localized or r.kind in UNMATCHABLE or len(matching.stages) == 1:
            r.matcher = det.spec.name if r.localized else None
            return r
        tried.append(r)
        r.reason = f"{det.spec.name}: {r.reason}"
    last = tried[-1]
    last.reason = " | ".join(t.reason for t in tried)
    last.evidence = next((t.evidence for t in reversed(tried) if t.evidence is not None), None)
    return last


def localize_one(job: QueryJob, det: Detector, cache: FeatureCache, where: str, terrain=None,
                 trust: bool = True) -> QueryResult:
    """Match one query against its candidate tiles and keep the accepted match with the most inliers, if the
    evidence backs it (matching/evidence.py: a second tile agreeing, or twice any other place's inliers).

    Args:
        job: the query's image, camera and candidates.
        det: the matcher.
        cache: tile features, shared by the queries of one worker.
        where: 'footprint' or 'camera'.
        terrain: a DEM: the chosen match's pixels are lifted onto it and the camera's pose solved (PnP).
        trust: refuse a match the evidence does not back; False: weigh it but leave the decision to the caller
            (the tracker, whose candidates lie around a prediction it checks the fix against).

    Returns:
        QueryResult: the estimate and the reason when no candidate is accepted.
    """
    t0 = time.perf_counter()

    def refused(reason: str, kind: str) -> QueryResult:
        return QueryResult(job.index, False, None, -1, 0, 0, reason, kind, time.perf_counter() - t0, None)

    if not Path(job.image).exists():
        return refused(f"drone image {job.image} does not exist", "drone image missing")
    try:
        size = header_size(Path(job.image))[:2]  # a FIFO, a non-image or a declared size too big: refused here
    except InputError as exc:
        return refused(f"drone image {exc}", "drone image unreadable")
    cam = job.camera
    if not (cam.width > 0 and cam.height > 0):  # imported queries may not record the image size
        cam = QueryCamera(**{**asdict(cam), "width": size[0], "height": size[1]})
    if where == "camera" and not np.isfinite([cam.fx, cam.fy, cam.cx, cam.cy, cam.roll, cam.pitch]).all():
        return refused("--query-location camera needs the query's attitude and intrinsics, which the dataset "
                       "does not record; use --query-location footprint", "no attitude")
    model_px = cam.ground_pixel()
    view = DroneView(Path(job.image), det, None if model_px is None else model_px * cam.width / size[0], cam)
    best, reasons, places = None, [], []
    for stage in range(view.stages()):  # the pose's heading; its flip when that matched no tile, or only weakly
        seeds, stage_reasons = _seeds(job, view, cache, size, cam, where, det, stage)
        if view.undecodable:
            return refused(f"drone image {view.path} cannot be decoded", "drone image unreadable")
        places += [Place(i, tuple(est.xy), m.inliers) for i, m, est, _, _ in seeds]
        got = _confirmed(seeds, job, view, size, cam, where, det, stage_reasons, places)
        reasons = reasons or stage_reasons
        if got is not None and (best is None or got[1].inliers > best[1].inliers):
            best = got
        if best is not None and best[1].inliers >= STRONG * det.opts.min_inliers:
            break
    if best is None and view.small and view.most_features() <= 0:
        return refused(f"the drone image is {view.small}", "image too small")
    if best is None and 0 <= view.most_features() < det.seed_inliers:
        return refused(f"the drone image has fewer than {det.seed_inliers} features at every "
                       "tile's scale: too little texture", "too little texture")
    if best is None:
        return refused("no top-K tile matched: " + "; ".join(reasons), "no tile matched")
    i, m, est, tile_shape, _ = best
    evidence = weigh(Place(i, tuple(est.xy), m.inliers), inlier_spread(m.src, size), places,
                     footprint_side(est.image_to_ground, cam.corners()), det.seed_inliers - 1)
    if trust and evidence.confidence is None:
        r = refused(f"rank {job.candidates[i].rank}'s match refused: {evidence.reason}", "ambiguous match")
        r.evidence = evidence
        return r
    m, est = _final_geometry(job.candidates[i], m, est, tile_shape, view, size, cam, where, det)
    xy, att, pnp = est.xy, attitude_from(est.image_to_ground, cam), None
    if terrain is not None:
        pnp = pnp_estimate(m, job.candidates[i].bounds, tile_shape, size[::-1], cam, terrain, det.opts.reproj_px,
                           det.opts.min_inliers, where, att)
        if pnp.xy is not None:
            xy, att = pnp.xy, pnp.attitude
    return QueryResult(job.index, True, (float(xy[0]), float(xy[1])), i, m.inliers, m.matches, None, None,
                       time.perf_counter() - t0, est.image_to_ground.ravel().tolist(), att,
                       "pnp" if pnp is not None and pnp.xy is not None else "homography",
                       0 if pnp is None else pnp.inliers, None if pnp is None else pnp.reason, evidence)


def _final_geometry(cand: Candidate, m, est, tile_shape, view: DroneView, size, cam: QueryCamera, where: str,
                    det: Detector) -> tuple:
    """The chosen match and its estimate after the final fit (learned keypoints placed by correlation first: they
    sit on whole pixels), or as they were when that fit places the view nowhere."""
    final = det.opts.transform if det.opts.transform != "auto" else "similarity"
    if not (det.spec.learned or final != "similarity"):
        return m, est
    tile_gray = read_gray(Path(cand.path))
    fine = m if tile_gray is None else sharpen(view, m, tile_gray, final, det.spec.learned)
    if fine is m:
        return m, est
    est_fine = locate(fine.transform, cand.bounds, tile_shape, size[::-1], cam, where, det.opts.scale_tolerance)
    return (fine, est_fine) if est_fine.xy is not None else (m, est)


def _seeds(job: QueryJob, view: DroneView, cache: FeatureCache, size, cam: QueryCamera, where: str, det: Detector,
           stage: int) -> tuple[list, list[str]]:
    """The first pass over the job's candidates: every accepted match (Detector.seed_inliers) as (candidate index,
    match, estimate, tile shape, tile features), most inliers first, and the reasons the others were refused."""
    seeds, reasons = [], []
    for i, c in enumerate(job.candidates):
        tf = cache.get(Path(c.path))
        if tf is None:
            reasons.append(f"rank {c.rank}: tile image {c.path} is missing or unreadable")
            continue
        m = fit_view(view, tf, (c.bounds[2] - c.bounds[0]) / tf.shape[1], stage)
        if view.undecodable:
            return [], reasons
        if m.transform is None:
            reasons.append(f"rank {c.rank}: {m.reason}")
            continue
        est = locate(m.transform, c.bounds, tf.shape, size[::-1], cam, where, det.opts.scale_tolerance)
        if est.xy is None:
            reasons.append(f"rank {c.rank}: {est.reason}")
            continue
        seeds.append((i, m, est, tf.shape, tf))
    seeds.sort(key=lambda s: -s[1].inliers)
    return seeds, reasons


def _confirmed(seeds: list, job: QueryJob, view: DroneView, size, cam: QueryCamera, where: str, det: Detector,
               reasons: list[str], places: list[Place]) -> tuple | None:
    """The seed with the most inliers after the second pass (the SEEDS strongest refined: each warped by its
    match into its tile's frame and matched again) that reaches --min-inliers; None when none does. Each
    refined match's place is added to ``places``."""
    best = None
    for i, m, est, shape, tf in seeds[:SEEDS] if det.opts.second_pass else seeds:
        if det.opts.second_pass:
            again = rematch(view, m, tf)
            if again is not m:
                est2 = locate(again.transform, job.candidates[i].bounds, shape, size[::-1], cam, where,
                              det.opts.scale_tolerance)
                if est2.xy is not None:
                    m, est = again, est2
                    places.append(Place(i, tuple(est.xy), m.inliers))
        if m.inliers < det.opts.min_inliers:
            reasons.append(f"rank {job.candidates[i].rank}: {m.inliers} inliers after the second pass, fewer than "
                           f"--min-inliers {det.opts.min_inliers}")
            continue
        if best is None or m.inliers > best[1].inliers:
            best = (i, m, est, shape, tf)
    return best


def _column(q, name, rows, default=np.nan):
    if name not in q.column_names:
        return np.full(len(rows), default, dtype=np.float64)
    return np.asarray(q.column(name).to_numpy(zero_copy_only=False), dtype=np.float64)[rows]


def _jobs(ds: Dataset, q, t, ranked, k: int) -> list[QueryJob]:
    """One job per scored query: its image, camera (from queries table ``q``) and top-``k`` tiles (``t``)."""
    es, per = ranked.es, ranked.per
    rows = es.query_rows
    cols = {n: _column(q, n, rows) for n in ("width", "height", "fx", "fy", "cx", "cy", "roll", "pitch", "yaw",
                                              "footprint_area", "alt")}
    b = np.stack([t.column(c).to_numpy() for c in ("minx", "miny", "maxx", "maxy")], -1)[es.tile_rows]
    jobs = []
    for i in range(len(rows)):
        cam = QueryCamera(**{n: float(v[i]) for n, v in cols.items() if n not in ("width", "height")},
                          width=int(cols["width"][i]) if np.isfinite(cols["width"][i]) else 0,
                          height=int(cols["height"][i]) if np.isfinite(cols["height"][i]) else 0)
        cands = [Candidate(r + 1, str(ds.tile_image(es.tile_paths[g])), tuple(float(v) for v in b[g]))
                 for r, g in enumerate(per.top[i, :k])]
        jobs.append(QueryJob(i, str(ds.image(es.query_images[i])), cam, cands))
    return jobs


def _workers(requested: int | None, n_queries: int, matcher: str) -> int:
    """--workers, or by default one thread per core with a chunk of queries each (OpenCV frees the GIL: 180
    full-size photos matched in 57 s on two threads, 77 s in two spawned processes, and 52 MB less); one for a
    learned matcher, whose torch threads use every core (two threads of it ran 188 s, one 168 s)."""
    if requested is not None:
        return requested
    if spec_of(matcher).learned:
        return 1
    return max(1, min(default_workers(), n_queries // CHUNK or 1))


def match_all(jobs: list[QueryJob], opts: LocalizeOptions, where: str, executor=None,
              terrain: TerrainSource | None = None) -> tuple[list[QueryResult], dict]:
    """Localize every job on ``executor``, or in this process, or on a pool of ``opts.workers`` threads.

    Args:
        jobs: the queries.
        opts: the LocalizeOptions.
        where: 'footprint' or 'camera'.
        executor: a cluster/executor.py Executor (--dask); None: the local pool.
        terrain: with --dem, the DEM each worker opens for PnP.

    Returns:
        (results in job order, cache counts).
    """
    workers = _workers(opts.workers, len(jobs), opts.match.matcher)
    # chunks of queries that share a top-1 tile go to the same worker, whose cache then holds its tiles
    order = sorted(range(len(jobs)), key=lambda i: (jobs[i].candidates[0].path, i))
    run = uuid.uuid4().hex
    threads = max(1, usable_cores() // workers) if executor is None else None  # torch's, side by side
    chunks = [MatchChunk(tuple(jobs[i] for i in order[s:s + CHUNK]), where, opts.match, opts.cache_tiles, run, terrain,
                         threads) for s in range(0, len(order), CHUNK)]
    results: list[QueryResult | None] = [None] * len(jobs)
    totals: dict[str, tuple[int, int]] = {}  # worker -> its cumulative (hits, misses)
    running = nullcontext(executor) if executor is not None else open_executor(workers=workers)
    with running as ex, tqdm(total=len(jobs), desc="localizing", unit="query", disable=not progress_enabled(),
                             leave=False) as bar:
        for _, (res, (worker, h, m)) in ex.imap(match_chunk, chunks, label=MatchChunk.label):
            totals[worker] = max(totals.get(worker, (0, 0)), (h, m), key=sum)
            for r in res:
                results[r.index] = r
            bar.update(len(res))
        slots = ex.slots
    hits = sum(h for h, _ in totals.values())
    misses = sum(m for _, m in totals.values())
    return results, {"workers": slots, "tile_feature_hits": hits, "tile_feature_misses": misses}


def error_stats(err: np.ndarray, accuracy_m=ACCURACY_M) -> dict:
    """Median, percentiles, mean (= Dis@1 when these are top-1 errors) and accuracy within d metres."""
    err = np.asarray(err, np.float64)
    if not len(err):
        return {"queries": 0}
    p = np.percentile(err, [25, 50, 75, 90, 95])
    out = {"queries": int(len(err)), "mean_m": float(err.mean()), "median_m": float(p[1]), "p25_m": float(p[0]),
           "p75_m": float(p[2]), "p90_m": float(p[3]), "p95_m": float(p[4])}
    for d in accuracy_m:
        out[f"within_{d:g}m"] = float(np.mean(err <= d))
    return out


@locked("out", reads=("dataset",))
def localize(dataset: Path, out: Path, opts: LocalizeOptions, embeddings: Path | None = None,
             checkpoint: Path | None = None, model=None, overwrite: bool = False, executor=None) -> dict:
    """`gtauav localize`: refine each scored query's retrieval to metres.

    Args:
        dataset: the paired dataset; a reader lock is held on it.
        out: the report folder (localized.parquet, metrics.json, report.md, plots/).
        opts: the LocalizeOptions.
        embeddings: a folder of precomputed embeddings; or
        checkpoint: a `gtauav train` checkpoint; or
        model: an Encoder in memory.
        overwrite: replace a report in ``out``.
        executor: embed and match on this cluster/executor.py Executor (--dask); None: embed in this process
            and match on a local pool.

    Returns:
        metrics.json's content.
    """
    opts.validate()
    ds = Dataset.of(dataset)
    out = Path(out)
    ds.refuse_as_output(out)
    refuse_output(out, "report")
    if (out / METRICS_JSON).exists() and not overwrite:
        raise DatasetError(f"{out / METRICS_JSON} exists; pass --overwrite to replace the localization report")
    t0 = time.perf_counter()
    terrain = _terrain_source(ds, opts.dem)  # read and checked before anything is embedded
    ranked = rank(ds, opts.ranking, embeddings=embeddings, checkpoint=checkpoint, model=model, top_n=opts.top_k,
                  executor=executor or SERIAL, work=out / SHARDS_DIR)
    give_back_freed()  # the embedding's activations: matching starts from the model's own memory
    k = min(opts.top_k, ranked.gallery_size)
    notes = []
    if k < opts.top_k:
        notes.append(f"--top-k {opts.top_k} is larger than the gallery ({ranked.gallery_size} tiles): all of them were tried")
        log.warning(notes[-1])
    q_table = ds.read("queries")
    t_table = ds.read("tiles", ["minx", "miny", "maxx", "maxy"])
    jobs = _jobs(ds, q_table, t_table, ranked, k)
    t1 = time.perf_counter()
    results, pool_info = match_all(jobs, opts, opts.ranking.query_location, executor, terrain)
    t_match = time.perf_counter() - t1
    give_back_freed()  # the matchers' images and tile features: the report's plots start from what is left

    e = _estimates(ds, ranked, results, q_table, t_table)
    result = _metrics(ds, ranked, results, e, opts, k, notes, pool_info)
    result["seconds"] = {"rank": t1 - t0, "match": t_match, "per_query_wall": t_match / max(len(results), 1),
                         "per_query_median_in_worker": float(np.median([r.seconds for r in results])) if results else None,
                         "total": time.perf_counter() - t0}
    out.mkdir(parents=True, exist_ok=True)
    (out / METRICS_JSON).unlink(missing_ok=True)  # the commit marker goes first and comes back last
    _write_localized(out / LOCALIZED, ds, ranked, results, e, k)
    write_report(out, result, e.err, e.retrieval_err, e.ok)
    write_text_atomic(out / METRICS_JSON, json.dumps(result, indent=2) + "\n")
    return result


def _terrain_source(ds: Dataset, dem: Path | None) -> TerrainSource | None:
    """--dem's TerrainSource over the dataset's map (one map: a DEM is in one dataset CRS)."""
    if dem is None:
        return None
    if ds.is_multi_map:
        raise UsageError(f"--dem: {ds.path} holds {len(ds.maps())} maps in their own CRSs; localize one map's dataset "
                         "on its DEM at a time")
    m = ds.maps()[0]
    source = TerrainSource.of(dem, m.crs_wkt, m.grid.bounds)
    source.terrain()  # here, once: a DEM that cannot serve (coverage, no heights, a forged size) is refused now
    return source


@dataclass
class _Estimates:
    """Each query's estimate (its chosen tile's map CRS, or the top-1 tile centre when not localized)
    and its errors, refined and retrieval-only."""

    ok: np.ndarray  # localized
    chosen: np.ndarray  # gallery position of the tile the estimate came from
    xy: np.ndarray
    map: np.ndarray  # the estimate's map (None in a single-map dataset)
    lonlat: np.ndarray
    err: np.ndarray  # metres; geodesic between maps
    retrieval_err: np.ndarray  # the top-1 tile centre's distance
    top1_positive: np.ndarray
    pose_yaw: np.ndarray  # the yaw the query's metadata gives (NaN when unknown)
    heading_gap: np.ndarray  # degrees between the matched heading and pose_yaw (NaN when either is unknown)
    camera_err: np.ndarray  # metres in 3D between the camera the match gives and the pose's (NaN when unknown)


def _estimates(ds: Dataset, ranked, results: list[QueryResult], q_table, t_table) -> _Estimates:
    es, per = ranked.es, ranked.per
    crs_of = {m.name: m.crs_wkt for m in ds.maps()}
    if ds.is_multi_map:
        tile_map = np.asarray(t_table.column("map").to_pylist(), dtype=object)[es.tile_rows]
        q_map = np.asarray(q_table.column("map").to_pylist(), dtype=object)[es.query_rows]
    else:
        tile_map = np.full(len(es.tile_ids), None, dtype=object)
        q_map = np.full(len(es.query_ids), None, dtype=object)
    ok = np.array([r.localized for r in results])
    chosen = np.array([per.top[i, r.chosen if r.localized else 0] for i, r in enumerate(results)])
    xy = es.tile_xy[chosen].copy()  # the fallback: the top-1 tile centre
    for i, r in enumerate(results):
        if r.localized:
            xy[i] = r.xy
    est_map = tile_map[chosen]
    yaw = _column(q_table, "yaw", es.query_rows)
    heading = np.array([np.nan if r.attitude is None else r.attitude.heading for r in results])
    return _Estimates(ok, chosen, xy, est_map, lonlat_by_map(xy, est_map, crs_of),
                      ground_distance(xy, est_map, es.query_xy, q_map, crs_of), per.top_dist[:, 0],
                      per.top_positive[:, 0], yaw, heading_gap(heading, yaw),
                      _camera_errors(results, q_table, es.query_rows))


def _camera_errors(results: list[QueryResult], q, rows) -> np.ndarray:
    """Each localized query's camera error in 3D against its pose: PnP's (x, y, z in the DEM's datum) against
    (cam_x, cam_y, cam_z); a homography's (x, y, height above its ground plane) against (cam_x, cam_y, the
    height above the ground under the camera). NaN where the match or the dataset does not give both."""
    cx, cy, cz = (_column(q, c, rows) for c in ("cam_x", "cam_y", "cam_z"))
    gz, alt = _column(q, "ground_z", rows), _column(q, "alt", rows)
    height = np.where(np.isfinite(cz) & np.isfinite(gz), cz - gz, alt)
    err = np.full(len(results), np.nan)
    for i, r in enumerate(results):
        a = r.attitude
        if a is None or a.position is None:
            continue
        got = (a.position[0], a.position[1], a.z) if r.method == "pnp" else tuple(a.position)
        want = (cx[i], cy[i], cz[i] if r.method == "pnp" else height[i])
        err[i] = float(np.linalg.norm(np.subtract(got, want)))
    return err


def _metrics(ds: Dataset, ranked, results, e: _Estimates, opts: LocalizeOptions, k: int, notes, pool_info) -> dict:
    """metrics.json (docs/localization.md), less the timings."""
    es, ok, err, r_err, top1 = ranked.es, e.ok, e.err, e.retrieval_err, e.top1_positive
    kinds: dict[str, int] = {}
    for r in results:
        if r.kind:
            kinds[r.kind] = kinds.get(r.kind, 0) + 1
    by_alt = []
    for lo, hi in altitude_bands(es.query_alt):
        sel = (es.query_alt >= lo) & (es.query_alt < hi)
        if sel.any():
            by_alt.append({"altitude_m": [lo, hi], "localized_share": float(ok[sel].mean()),
                           "refined": error_stats(err[sel]), "retrieval": error_stats(r_err[sel])})
    refined_dis1, retrieval_dis1 = float(err.mean()), float(r_err.mean())
    return {
        "dataset": str(ds.path),
        "dataset_fingerprint": ds.fingerprints(("queries",)),  # refine and validate check a report is this one's
        "model": ranked.source,
        "settings": {"top_k": k, "split": opts.ranking.split, "queries": opts.ranking.queries,
                     "gallery": opts.ranking.gallery,
                     "gallery_zooms": opts.ranking.gallery_zooms, "query_location": opts.ranking.query_location,
                     **asdict(opts.match)},
        "queries": len(results),
        "queries_without_positive": int(sum(len(p) == 0 for p in es.positives)),
        "localized": int(ok.sum()),
        "localized_share": float(ok.mean()),
        "not_localized_reasons": kinds,
        "refined": error_stats(err),
        "refined_localized_only": error_stats(err[ok]),
        "retrieval": error_stats(r_err),
        "top1_positive": {"queries": int(top1.sum()), "localized_share": float(ok[top1].mean()) if top1.any() else None,
                          "refined": error_stats(err[top1]), "retrieval": error_stats(r_err[top1])},
        "dis@1_m": {"refined": refined_dis1, "retrieval": retrieval_dis1,
                    "ratio": retrieval_dis1 / refined_dis1 if refined_dis1 > 0 else None},
        "by_altitude": by_alt,
        "confidence": _confidence_summary(results, err),
        "heading": _heading_summary(es.query_ids, e),
        "camera": _camera_summary(results, e, opts),
        "matching": pool_info,
        "notes": notes,
    }


def _attitude_columns(results: list[QueryResult], e: _Estimates) -> dict:
    """heading_deg, roll_deg, pitch_deg, camera_x/y/height_m (null where the match does not give them), the
    pose's yaw, and heading_gap_deg / heading_disagrees (null where the heading or the pose's yaw is unknown)."""
    def col(get):
        return pa.array([None if r.attitude is None or get(r.attitude) is None else float(get(r.attitude))
                         for r in results], type=pa.float64())

    known = np.isfinite(e.heading_gap)
    return {
        "heading_deg": col(lambda a: a.heading),
        "roll_deg": col(lambda a: a.roll), "pitch_deg": col(lambda a: a.pitch),
        "camera_x": col(lambda a: None if a.position is None else a.position[0]),
        "camera_y": col(lambda a: None if a.position is None else a.position[1]),
        "camera_height_m": col(lambda a: None if a.position is None else a.position[2]),
        "camera_z": col(lambda a: a.z),
        "camera_error_m": pa.array(e.camera_err, mask=~np.isfinite(e.camera_err), type=pa.float64()),
        "pose_yaw": e.pose_yaw,
        "heading_gap_deg": pa.array(e.heading_gap, mask=~known, type=pa.float64()),
        "heading_disagrees": pa.array(e.heading_gap > HEADING_TOLERANCE, mask=~known, type=pa.bool_()),
    }


def _camera_summary(results: list[QueryResult], e: _Estimates, opts: LocalizeOptions) -> dict:
    """The camera's 3D error by how it was solved; with --dem, how many PnP solved and why the others did not."""
    method = np.array([r.method for r in results], dtype=object)
    known = np.isfinite(e.camera_err)
    out = {m: error_stats(e.camera_err[known & (method == m)], CAMERA_ACCURACY_M) for m in ("homography", "pnp")}
    if opts.dem is not None:
        refused: dict[str, int] = {}
        for r in results:
            if r.localized and r.pnp_reason:
                key = re.sub(r"\d+", "N", r.pnp_reason)  # by kind: "PnP: N inliers of N, fewer than ..."
                refused[key] = refused.get(key, 0) + 1
        out |= {"dem": str(opts.dem), "pnp_solved": int((method == "pnp").sum()), "pnp_refused": refused}
    return out


def _confidence_summary(results: list[QueryResult], err: np.ndarray) -> dict:
    """Per confidence label (matching/evidence.py): localized queries, and how many lie more than 20 m off; and how
    many matches were refused as ambiguous (a refused match has no position to measure)."""
    out: dict[str, dict] = {}
    for r, e in zip(results, err):
        label = r.evidence.confidence if r.localized and r.evidence is not None else None
        if label is not None:
            c = out.setdefault(label, {"localized": 0, "over_20m": 0})
            c["localized"] += 1
            c["over_20m"] += int(e > WRONG_M)
    return {"wrong_m": WRONG_M, **out, "refused_as_ambiguous": sum(r.kind == "ambiguous match" for r in results)}


def _heading_summary(query_ids, e: _Estimates) -> dict:
    """How many localized queries have a heading to compare, and which disagree with their pose's yaw."""
    known = np.isfinite(e.heading_gap)
    bad = known & (e.heading_gap > HEADING_TOLERANCE)
    return {"tolerance_deg": HEADING_TOLERANCE, "compared": int(known.sum()), "disagree": int(bad.sum()),
            "median_gap_deg": float(np.median(e.heading_gap[known])) if known.any() else None,
            "disagreeing_queries": [str(q) for q in query_ids[bad]]}


def _write_localized(path: Path, ds: Dataset, ranked, results, e: _Estimates, k: int) -> None:
    """localized.parquet: one row per query, a GeoParquet point (lon/lat when there are several maps)."""
    es, multi = ranked.es, ds.is_multi_map
    types = LOCALIZED_TABLE.fields()
    evidence = evidence_columns([r.evidence for r in results], [r.localized for r in results])
    cols = {
        "query_id": es.query_ids,
        **({"map": np.asarray(e.map, dtype=str)} if multi else {}),
        "localized": e.ok,
        "fallback": ~e.ok,
        "x": e.xy[:, 0], "y": e.xy[:, 1], "lon": e.lonlat[:, 0], "lat": e.lonlat[:, 1],
        "tile_id": es.tile_ids[e.chosen],
        "tile_rank": np.array([r.chosen + 1 if r.localized else 1 for r in results], dtype=np.int32),
        "inliers": np.array([r.inliers for r in results], dtype=np.int32),
        "matcher": pa.array([r.matcher for r in results], type=pa.string()),
        "method": pa.array([r.method if r.localized else None for r in results], type=pa.string()),
        "pnp_inliers": np.array([r.pnp_inliers for r in results], dtype=np.int32),
        "matches": np.array([r.matches for r in results], dtype=np.int32),
        "true_x": es.query_xy[:, 0], "true_y": es.query_xy[:, 1],
        "error_m": e.err,
        "retrieval_error_m": e.retrieval_err,
        "top1_positive": e.top1_positive,
        "positive_in_top_k": ranked.per.top_positive[:, :k].any(axis=1),
        "alt": es.query_alt,
        "reason": pa.array([r.reason for r in results], type=pa.string()),
        "seconds": np.array([r.seconds for r in results]),
        **{k: pa.array(v, type=types[k].type) for k, v in evidence.items()},
        "image_to_ground": pa.array([r.image_to_ground for r in results], type=pa.list_(pa.float64())),
        **_attitude_columns(results, e),
    }
    if multi:  # one CRS per geometry column: lon/lat places every map's estimates
        points, crs = shapely.points(e.lonlat), lonlat_wkt()
    else:
        points, crs = shapely.points(e.xy), ds.maps()[0].crs_wkt
    write_table(path, cols, geometry=points, geometry_column="position", crs_wkt=crs)
    check_written(path)
