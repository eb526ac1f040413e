"""`gtauav index`: a dataset's tiles embedded once, as a gallery index that `gtauav locate` searches.

INDEX/ holds (docs/locate.md):
- index.json: the format, the dataset (path, and a fingerprint of its tile table and tiling
  section), the model (its identity: backbone, input size, where its weights came from, and
  the checkpoint's SHA-256 when there is one), the embedding size, the tile count, the maps'
  CRSs and the search (exact, or faiss HNSW); written last, so a folder without it is no index;
- tiles.parquet: tile_id, map, zoom, path (relative to the dataset), bounds and centre;
- embeddings.npy: float32 (tiles, dim), L2-normalised, in tiles.parquet's order;
- hnsw.faiss: the approximate index, for galleries past ``ANN_FROM`` tiles.

Search (measured by benchmarks/bench_index.py on 1,000,000 random 320-d unit vectors, 2 cores):
exact by default: batches of photos through faiss's flat inner-product index when faiss is
installed (a BLAS product and a heap per query: 3.8 ms a photo in batches of 100, 9.3 ms in
batches of 20, recall 1.0), single photos through numpy (55 ms: a scan of 1.28 GB, where
faiss takes 135 ms), since an HNSW graph on such vectors reached a recall@20 of only
0.25-0.70 (efSearch 64-512, on 100,000 of them). `--search hnsw` builds one
(faiss, M 32) for galleries of real embeddings too large to scan, whose neighbourhoods are far
more structured than random vectors; it is the default past ``ANN_FROM`` tiles, where a flat
index no longer fits in memory. A stale index (the dataset's tiles changed) or one built with
another model than the one asked for is refused in one line.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from ..cluster.executor import SERIAL, Executor
from ..dataset import Dataset
from ..encode.shards import WORK_DIR, remove_work
from ..encode.source import ModelSource
from ..errors import DatasetError, UsageError, one_line
from ..learn import EMBED_BATCH, MAX_IMG_SIZE
from ..tables.atomic import atomic_path, write_text_atomic
from ..tables.folders import refuse_output
from ..tables.geoparquet import write_table
from ..tables.lock import locked
from ..tables.manifest import file_fingerprint, file_sha256
from ..tables.reports import INDEX, INDEX_EMBEDDINGS, INDEX_HNSW, INDEX_JSON, INDEX_TILES, INDEX_TILES_TABLE, Report, check_written
from ..tables.schema import check
from ..version import __version__

FORMAT = "gtauav-index/1"
ANN_FROM = 4_000_000  # tiles: from here on an HNSW graph (5 GB of 320-d float32 to scan), below it exact search
HNSW_M, HNSW_EF_CONSTRUCTION, HNSW_EF_SEARCH = 32, 80, 128
FLAT_FROM = 16  # queries at once from which faiss's flat index beats numpy (one query: numpy 55 ms, faiss 135 ms)
TILE_COLUMNS = INDEX_TILES_TABLE.required()  # tiles.parquet's columns (tables/reports.py), map aside


def dataset_fingerprint(ds: Dataset) -> dict:
    """What the index was built from: the tiling section's version and the tile table's fingerprint."""
    fp = file_fingerprint(ds.table_path("tiles"))
    return {"tiles_version": ds.section("tiles").get("version"), "tiles_size": fp["size"],
            "tiles_sampled_sha256": fp["sampled_sha256"]}


def model_identity(model, checkpoint: Path | None) -> dict:
    """What makes two models embed alike: backbone, input size, the weights' origin (and file hash)."""
    cfg = model.config
    out = {"backbone": cfg["backbone"], "img_size": cfg["img_size"], "embedding_dim": cfg.get("embedding_dim"),
           "init": cfg.get("init", {"kind": "unrecorded"})}
    if checkpoint is not None:
        out["checkpoint"] = str(Path(checkpoint).resolve())
        out["checkpoint_sha256"] = file_sha256(checkpoint)
    return out


def same_model(recorded: dict, asked: dict) -> str | None:
    """Why the model asked for differs from the index's (None when it does not)."""
    for key in ("backbone", "img_size", "embedding_dim", "checkpoint_sha256", "init"):
        if recorded.get(key) != asked.get(key):
            return f"{key} {asked.get(key)!r} (the index was built with {recorded.get(key)!r})"
    return None


def weights_digest(model) -> str:
    """SHA-256 of the first and last tensors of the model's state dict: tells two seeds or files apart."""
    h = hashlib.sha256()
    state = model.state_dict()
    keys = list(state)
    for key in keys[:4] + keys[-2:]:
        h.update(key.encode())
        h.update(state[key].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@locked("out", reads=("dataset",))
def build_index(dataset, out: Path, model=None, checkpoint: Path | None = None, search: str = "auto",
                overwrite: bool = False, batch_size: int = EMBED_BATCH, device: str | None = None, precision: str = "auto",
                executor: Executor = SERIAL) -> dict:
    """`gtauav index`: embed every tile of a dataset and write the search index.

    Args:
        dataset: the tiled dataset; a reader lock is held on it.
        out: the index folder (module docstring).
        model: an Encoder or a LazyModel; or
        checkpoint: a `gtauav train` checkpoint.
        search: exact, hnsw (faiss) or auto (hnsw from ANN_FROM tiles on).
        overwrite: replace an index in ``out``.
        batch_size: tiles per batch.
        device: the torch device.
        precision: autocast of the backbone.
        executor: SERIAL embeds here; another cluster/executor.py Executor (--dask) in shards, kept in
            OUT/.embedding until merged into embeddings.npy.

    Returns:
        index.json's content.
    """
    from ..encode.embed import embed

    out = Path(out)
    ds = Dataset.of(dataset)
    ds.refuse_as_output(out)
    refuse_output(out, "index")
    if (out / INDEX_JSON).exists() and not overwrite:
        raise DatasetError(f"{out / INDEX_JSON} exists; pass --overwrite to replace the index")
    source = ModelSource.one_of(checkpoint, model=model, accepts=("checkpoint", "model"))
    ds.require("tiles")
    tiles = ds.read("tiles", TILE_COLUMNS + (["map"] if ds.is_multi_map else []))
    tiles = tiles.select([c for c in TILE_COLUMNS + ["map"] if c in tiles.column_names])
    paths = [ds.tile_image(p) for p in tiles.column("path").to_pylist()]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise DatasetError(f"{len(missing)} tile image(s) missing, e.g. {missing[0]}; rerun `gtauav tile`")
    model, _ = source.resolve()
    t0 = time.perf_counter()
    emb = embed(model, paths, "satellite", executor, batch_size, device, precision, checkpoint, out / WORK_DIR)
    model_id = {**model_identity(model, checkpoint), "weights_digest": weights_digest(model)}
    record = write_index(out, ds, tiles, emb, model_id, search, overwrite=True)
    remove_work(out / WORK_DIR)
    record["seconds_embed"] = time.perf_counter() - t0
    return record


@dataclass
class GalleryIndex:
    """An opened index: its record, tile table, embeddings (memory-mapped) and search."""

    path: Path
    record: dict
    tiles: pa.Table
    embeddings: np.ndarray
    _ann: object = None  # the HNSW graph, when the index has one
    _flat: object = None  # faiss's flat index for batches, built on first use

    @property
    def dataset(self) -> Dataset:
        """The dataset whose tiles the index holds."""
        return Dataset(self.record["dataset"])

    def search(self, queries: np.ndarray, k: int, subset: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The best tiles for each query embedding.

        Args:
            queries: (Q, D) L2-normalised embeddings (ask for many at once: a batch costs little more than one).
            k: tiles per query.
            subset: tile rows the search is restricted to (exactly), or None for all.

        Returns:
            (scores, tile rows), each (Q, k'), k' = min(k, candidates), best first.
        """
        q = np.ascontiguousarray(queries, np.float32)
        exact = self.record.get("search") == "exact"
        if exact and subset is None and len(q) >= FLAT_FROM and self._flat is None:
            self._flat = _flat(self.embeddings)  # faiss's flat index, built on first use (None without faiss)
        if exact and subset is None and len(q) >= FLAT_FROM and self._flat is not None:
            scores, rows = self._flat.search(q, min(k, len(self.embeddings)))
            return scores, rows.astype(np.int64)
        if subset is None and self._ann is not None:
            scores, rows = self._ann.search(q, min(k, len(self.embeddings)))
            return scores, rows.astype(np.int64)
        rows = None if subset is None else np.asarray(subset, np.int64)
        if rows is not None and not len(rows):
            return np.zeros((len(q), 0), np.float32), np.zeros((len(q), 0), np.int64)
        return exact_top_k(q, self.embeddings, rows, k)


def exact_top_k(q: np.ndarray, gallery: np.ndarray, rows: np.ndarray | None, k: int, chunk: int = 131072):
    """Exact top-k inner products, in chunks of tiles.

    Args:
        q: (Q, D) queries.
        gallery: (G, D) embeddings, read in slices, never copied.
        rows: the gallery rows to search, or None for every row.
        k: how many.
        chunk: tiles per chunk (memory is Q x chunk scores).

    Returns:
        (scores, rows), each (Q, k'), best first.
    """
    n = len(gallery) if rows is None else len(rows)
    k = min(k, n)
    best_s = np.full((len(q), 0), -np.inf, np.float32)
    best_r = np.zeros((len(q), 0), np.int64)
    for s in range(0, n, chunk):
        part = np.arange(s, min(n, s + chunk)) if rows is None else rows[s:s + chunk]
        block = gallery[s:s + chunk] if rows is None else gallery[part]
        scores = q @ np.asarray(block, np.float32).T
        cand_s = np.concatenate([best_s, scores], 1)
        cand_r = np.concatenate([best_r, np.broadcast_to(part, scores.shape)], 1)
        take = np.argpartition(-cand_s, k - 1, axis=1)[:, :k] if cand_s.shape[1] > k else \
            np.broadcast_to(np.arange(cand_s.shape[1]), (len(q), cand_s.shape[1]))
        best_s = np.take_along_axis(cand_s, take, 1)
        best_r = np.take_along_axis(cand_r, take, 1)
    order = np.argsort(-best_s, axis=1, kind="stable")
    return np.take_along_axis(best_s, order, 1), np.take_along_axis(best_r, order, 1)


def _flat(embeddings: np.ndarray):
    """faiss's exact inner-product index over the embeddings; None when faiss is not installed."""
    try:
        import faiss
    except ImportError:
        return None
    index = faiss.IndexFlatIP(embeddings.shape[1])
    index.add(np.ascontiguousarray(embeddings, np.float32))
    return index


def build_hnsw(embeddings: np.ndarray):
    """faiss HNSW graph over the embeddings (inner product), efSearch preset."""
    try:
        import faiss
    except ImportError:
        raise UsageError("a gallery this large needs faiss for its approximate index: pip install faiss-cpu "
                         "(or gtauav[index]); or pass --search exact") from None
    index = faiss.IndexHNSWFlat(embeddings.shape[1], HNSW_M, faiss.METRIC_INNER_PRODUCT)
    index.hnsw.efConstruction = HNSW_EF_CONSTRUCTION
    index.add(np.ascontiguousarray(embeddings, np.float32))
    index.hnsw.efSearch = HNSW_EF_SEARCH
    return index


def write_index(out: Path, ds: Dataset, tiles: pa.Table, embeddings: np.ndarray, model_id: dict, search: str,
                overwrite: bool = False) -> dict:
    """Write the index folder: the files first, index.json (the commit) last.

    Args:
        out: the index folder.
        ds: the dataset indexed.
        tiles: its tile table.
        embeddings: (G, D) tile embeddings.
        model_id: what produced them.
        search: the search kind recorded.
        overwrite: replace an index there.

    Returns:
        index.json's content.
    """
    out = Path(out)
    if (out / INDEX_JSON).exists() and not overwrite:
        raise DatasetError(f"{out / INDEX_JSON} exists; pass --overwrite to replace the index")
    if search not in ("auto", "exact", "hnsw"):
        raise UsageError(f"--search {search!r}: choose auto, exact or hnsw")
    kind = ("hnsw" if len(embeddings) >= ANN_FROM else "exact") if search == "auto" else search
    out.mkdir(parents=True, exist_ok=True)
    (out / INDEX_JSON).unlink(missing_ok=True)
    t0 = time.perf_counter()
    with atomic_path(out / INDEX_EMBEDDINGS) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.ascontiguousarray(embeddings, np.float32))
    fields = INDEX_TILES_TABLE.fields()
    write_table(out / INDEX_TILES, {c: tiles.column(c).cast(fields[c].type) for c in tiles.column_names})
    check_written(out / INDEX_TILES)
    (out / INDEX_HNSW).unlink(missing_ok=True)
    if kind == "hnsw":
        import faiss

        graph = build_hnsw(embeddings)
        with atomic_path(out / INDEX_HNSW) as tmp:
            faiss.write_index(graph, str(tmp))
    record = {
        "format": FORMAT, "version": __version__, "dataset": str(ds.path.resolve()),
        "dataset_fingerprint": dataset_fingerprint(ds), "model": model_id,
        "embedding_dim": int(embeddings.shape[1]), "tiles": int(len(embeddings)), "search": kind,
        "hnsw": {"M": HNSW_M, "efConstruction": HNSW_EF_CONSTRUCTION, "efSearch": HNSW_EF_SEARCH} if kind == "hnsw" else None,
        "maps": {str(m.name): {"crs_wkt": m.crs_wkt} for m in ds.maps()}, "multi_map": ds.is_multi_map,
        "seconds_write": time.perf_counter() - t0,
    }
    write_text_atomic(out / INDEX_JSON, json.dumps(record, indent=2) + "\n")
    return record


INDEX_RECORD = {  # what index.json must hold; every size in it bounded before anything is allocated by it
    "type": "object",
    "required": ["format", "dataset", "dataset_fingerprint", "model", "embedding_dim", "tiles", "search", "maps",
                 "multi_map"],
    "properties": {
        "dataset": {"type": "string", "minLength": 1},
        "dataset_fingerprint": {"type": "object"},
        "model": {"type": "object", "required": ["backbone", "img_size"], "properties": {
            "backbone": {"type": "string", "minLength": 1},
            "img_size": {"type": "integer", "minimum": 8, "maximum": MAX_IMG_SIZE},
            "checkpoint": {"type": "string", "minLength": 1}, "init": {"type": "object"}}},
        "embedding_dim": {"type": "integer", "minimum": 1, "maximum": 65536},
        "tiles": {"type": "integer", "minimum": 1},
        "search": {"enum": ["exact", "hnsw"]},
        "hnsw": {"type": ["object", "null"], "properties": {
            "efSearch": {"type": "integer", "minimum": 1, "maximum": 65536}}},
        "maps": {"type": "object", "minProperties": 1, "additionalProperties": {
            "type": "object", "required": ["crs_wkt"], "properties": {"crs_wkt": {"type": ["string", "null"]}}}},
        "multi_map": {"type": "boolean"},
    },
}
MAX_RECORD_BYTES = 1 << 24
FINITE_CHUNK = 65536  # embedding rows checked at once (memory-mapped: a gallery is never read whole)


def read_index_record(path: Path) -> dict:
    """INDEX/index.json, checked against INDEX_RECORD: one-line errors naming the key, its value and the fix."""
    path = Path(path)
    rec_path = path / INDEX_JSON
    if not rec_path.is_file():
        raise DatasetError(f"{path}: not a gtauav index (no {INDEX_JSON}); build one with `gtauav index DATASET --out {path}`")
    if rec_path.stat().st_size > MAX_RECORD_BYTES:  # ours are a few kB; a larger one is not ours
        raise DatasetError(f"{rec_path}: {rec_path.stat().st_size} bytes, not an index record; "
                           f"rebuild the index with `gtauav index DATASET --out {path} --overwrite`")
    try:
        record = json.loads(rec_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{rec_path}: not valid JSON ({exc})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise DatasetError(f"{rec_path}: format {record.get('format') if isinstance(record, dict) else None!r}, "
                           f"not {FORMAT!r}; rebuild it with `gtauav index`")
    check(record, INDEX_RECORD, str(rec_path), f"rebuild the index with `gtauav index DATASET --out {path} --overwrite`",
          DatasetError)
    return record


def output_beside(index_path: Path, out: Path, kind: str) -> Dataset:
    """The index's dataset, once ``out`` is checked to be a folder of its own.

    Args:
        index_path: the index read.
        out: the output folder: not another kind's folder, not inside the index, not the dataset or one of
            its own folders.
        kind: what will be written there (fixes, track).

    Returns:
        The Dataset the index was built from.

    Raises:
        UsageError: naming --out.
    """
    refuse_output(out, kind, inputs=(("index", index_path),))
    ds = Dataset(read_index_record(index_path)["dataset"])
    ds.refuse_as_output(out)
    return ds


def open_index(path: Path, check_dataset: bool = True) -> GalleryIndex:
    """An index folder, checked: its record, its files (readable, of the recorded shape, finite) and
    (``check_dataset``) that the dataset's tiles are the ones it was built from. One-line errors naming
    what differs and the fix."""
    path = Path(path)
    record = read_index_record(path)
    rebuild = f"rebuild it with `gtauav index DATASET --out {path} --overwrite`"
    if check_dataset:
        ds = Dataset(record["dataset"])
        if not ds.manifest_path.exists():
            raise DatasetError(f"{path}: its dataset {ds.path} is gone; rebuild the index where the dataset is")
        now = dataset_fingerprint(ds)
        if now != record["dataset_fingerprint"]:
            raise DatasetError(f"{path}: stale: the tiles of {ds.path} changed since the index was built; rebuild it "
                               f"with `gtauav index {ds.path} ... --out {path} --overwrite`")
    emb = _open_embeddings(path / INDEX_EMBEDDINGS, rebuild)
    tiles = Report(path, INDEX).table(INDEX_TILES, TILE_COLUMNS, fix=rebuild)
    want = (record["tiles"], record["embedding_dim"])
    if emb.shape != want or tiles.num_rows != record["tiles"]:
        raise DatasetError(f"{path}: {INDEX_EMBEDDINGS} is {emb.shape[0]} x {emb.shape[1]} and {INDEX_TILES} has "
                           f"{tiles.num_rows} rows, but {INDEX_JSON} records {want[0]} x {want[1]}; {rebuild}")
    ann = _open_hnsw(path / INDEX_HNSW, record, rebuild) if record["search"] == "hnsw" else None
    return GalleryIndex(path, record, tiles, emb, ann)


def _open_embeddings(file: Path, rebuild: str) -> np.ndarray:
    """embeddings.npy memory-mapped and checked: a 2-d float32 array that fits its file, every value finite."""
    try:
        emb = np.load(file, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"{file}: missing; {rebuild}") from None
    except (ValueError, OSError, EOFError) as exc:  # truncated, a header past the file, an object array
        raise DatasetError(f"{file}: not a readable embedding array ({one_line(exc, 160)}); {rebuild}") from None
    if not isinstance(emb, np.ndarray) or emb.ndim != 2 or emb.dtype != np.float32:
        raise DatasetError(f"{file}: holds {getattr(emb, 'dtype', type(emb).__name__)} of shape "
                           f"{getattr(emb, 'shape', '?')}, not a 2-d float32 array; {rebuild}")
    for s in range(0, len(emb), FINITE_CHUNK):
        bad = ~np.isfinite(emb[s:s + FINITE_CHUNK]).all(axis=1)
        if bad.any():
            row = s + int(np.argmax(bad))
            raise DatasetError(f"{file}: row {row + 1} (tile {row + 1} of tiles.parquet) holds NaN or infinite "
                               f"values; {rebuild}")
    return emb


def _open_hnsw(file: Path, record: dict, rebuild: str):
    """The HNSW graph, checked: faiss can read it, and it holds the index's tiles at its dimension."""
    try:
        import faiss
    except ImportError:
        raise UsageError(f"{file.parent}: its search is hnsw, which needs faiss: pip install faiss-cpu "
                         "(or gtauav[index])") from None
    if not file.is_file():
        raise DatasetError(f"{file}: missing; {rebuild}")
    try:
        ann = faiss.read_index(str(file))
    except RuntimeError as exc:  # faiss reports a damaged file as a RuntimeError with a C++ trace
        raise DatasetError(f"{file}: not a readable faiss index ({one_line(str(exc).splitlines()[-1], 120)}); "
                           f"{rebuild}") from None
    if not hasattr(ann, "hnsw") or ann.ntotal != record["tiles"] or ann.d != record["embedding_dim"]:
        raise DatasetError(f"{file}: an index of {ann.ntotal} vectors of {ann.d} dimensions, not the HNSW graph of "
                           f"{record['tiles']} x {record['embedding_dim']} {INDEX_JSON} records; {rebuild}")
    ann.hnsw.efSearch = (record.get("hnsw") or {}).get("efSearch", HNSW_EF_SEARCH)
    return ann
