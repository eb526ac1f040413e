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
    lengths = np.asarray(col.value_lengths()) if hasattr(col, "value_lengths") else None
    if lengths is not None and len(lengths) and (lengths != lengths[0]).any():
        bad = int(np.flatnonzero(lengths != lengths[0])[0])
        raise InputError(f"{path}: row {bad + 1} ({ids[bad]}) has a {lengths[bad]}-d embedding, others {lengths[0]}-d")
    emb = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float32).reshape(len(ids), -1)
    return ids, emb


def load_embeddings(folder: Path, kind: str, expected_ids: np.ndarray) -> np.ndarray:
    """Embeddings (len(expected_ids), D) in the order of ``expected_ids``; kind is 'queries' or 'gallery'."""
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
        if not np.issubdtype(emb.dtype, np.number):
            raise InputError(f"{npy_path}: holds {emb.dtype} values; give a float array (N, D)")
        emb = emb.astype(np.float32)
        if emb.ndim != 2 or len(emb) != len(expected_ids):
            raise InputError(
                f"{npy_path}: shape {emb.shape}, expected ({len(expected_ids)}, D) in the dataset's row order"
            )
        source = npy_path
    else:
        raise InputError(f"{folder}: neither {kind}.parquet nor {kind}.npy found")
    if not np.isfinite(emb).all():
        row = int(np.flatnonzero(~np.isfinite(emb).all(1))[0])
        raise InputError(f"{source}: embedding of {expected_ids[row]} has NaN or inf")
    return emb
