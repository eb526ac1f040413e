"""Precomputed embeddings in, checked against the dataset's ids.

A folder with either
- queries.parquet and gallery.parquet, each with an ``id`` column (query_id /
  tile_id) and an ``embedding`` column (list of floats, all the same length); or
- queries.npy and gallery.npy, (N, D) float arrays whose rows follow the row
  order of the dataset's queries.parquet and tiles.parquet (all rows).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from ..errors import InputError
from ..tables.geoparquet import read_table


def _from_parquet(path: Path) -> tuple[np.ndarray, np.ndarray]:
    table = read_table(path, ["id", "embedding"], "embeddings")
    ids = np.asarray(table.column("id").to_pylist(), dtype=object).astype(str)
    col = table.column("embedding").combine_chunks()
    if not (pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type)) \
            or not (pa.types.is_floating(col.type.value_type) or pa.types.is_integer(col.type.value_type)):
        raise InputError(f"{path}: column 'embedding' is {col.type}; give a list of floats per row")
    if not len(ids):
        raise InputError(f"{path}: has no rows")
    if col.null_count:
        bad = int(np.flatnonzero(np.asarray(col.is_null()))[0])
        raise InputError(f"{path}: row {bad + 1} ({ids[bad]}) has no embedding (null); give every row one")
    _refuse_duplicates(path, ids)
    lengths = np.asarray(col.value_lengths()) if hasattr(col, "value_lengths") else None
    if lengths is not None and len(lengths) and (lengths != lengths[0]).any():
        bad = int(np.flatnonzero(lengths != lengths[0])[0])
        raise InputError(f"{path}: row {bad + 1} ({ids[bad]}) has an embedding of {lengths[bad]} values, row 1 "
                         f"of {lengths[0]}; give every row the same length")
    emb = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float32).reshape(len(ids), -1)
    return ids, emb


def _refuse_duplicates(path: Path, ids: np.ndarray) -> None:
    uniq, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        dup = str(uniq[counts > 1][0])
        rows = np.flatnonzero(ids == dup)[:2] + 1
        raise InputError(f"{path}: id {dup!r} appears more than once (rows {rows[0]} and {rows[1]}); give one "
                         "embedding per id")


def _check_values(source: Path, emb: np.ndarray, ids) -> None:
    """Finite, at least one dimension, and small enough that float32 dot products stay finite."""
    if emb.shape[1] == 0:
        raise InputError(f"{source}: the embeddings have 0 dimensions; give (N, D) with D >= 1")
    if not np.isfinite(emb).all():
        row = int(np.flatnonzero(~np.isfinite(emb).all(1))[0])
        raise InputError(f"{source}: embedding of {ids[row]} has NaN or inf")
    norms = np.linalg.norm(emb.astype(np.float64), axis=1)
    if norms.max() > 1e18:  # its dot product with itself would pass float32's 3.4e38
        row = int(np.argmax(norms))
        raise InputError(f"{source}: embedding of {ids[row]} has length {norms[row]:.3g}, too large for float32 "
                         "similarities; scale the embeddings (e.g. L2-normalise them)")


def load_embeddings(folder: Path, kind: str, expected_ids: np.ndarray) -> np.ndarray:
    """Precomputed embeddings, checked and in the order the evaluation needs.

    Args:
        folder: holds queries / gallery embeddings (.parquet with id + embedding, or .npy in table order).
        kind: "queries" or "gallery".
        expected_ids: the ids, in order.

    Returns:
        float32 (len(expected_ids), D).

    Raises:
        InputError: missing or extra ids, a wrong shape, or values that are not finite.
    """
    folder = Path(folder)
    pq_path, npy_path = folder / f"{kind}.parquet", folder / f"{kind}.npy"
    if pq_path.exists():
        ids, emb = _from_parquet(pq_path)
        where = {k: i for i, k in enumerate(ids)}
        missing = [k for k in expected_ids if k not in where]
        if missing:
            raise InputError(
                f"{pq_path}: {len(missing)} id(s) of the dataset have no embedding, e.g. {', '.join(missing[:3])}"
            )
        emb = emb[[where[k] for k in expected_ids]]
        source = pq_path
    elif npy_path.exists():
        try:
            emb = np.load(npy_path, allow_pickle=False)
        except ValueError as exc:  # an object array, or not a .npy file at all
            raise InputError(f"{npy_path}: not a numeric .npy array ({exc}); save it with np.save(path, float_array)") from None
        if not (np.issubdtype(emb.dtype, np.floating) or np.issubdtype(emb.dtype, np.integer)):
            raise InputError(f"{npy_path}: holds {emb.dtype} values; give a real float array (N, D)")
        emb = emb.astype(np.float32)
        if emb.ndim != 2 or len(emb) != len(expected_ids):
            raise InputError(
                f"{npy_path}: shape {emb.shape}, expected ({len(expected_ids)}, D) in the dataset's row order"
            )
        source = npy_path
    else:
        raise InputError(f"{folder}: neither {kind}.parquet nor {kind}.npy found")
    _check_values(source, emb, expected_ids)
    return emb
