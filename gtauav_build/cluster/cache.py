"""What a worker opens once and keeps: mosaics, textures, DEMs, matchers, keyed by their picklable spec.

A rasterio dataset cannot be pickled and must not be shared between threads
(GDAL handles and rasterio.Env are per thread), so each worker thread keeps its
own, opened on first use from the spec the task carries. The few most recently
used are kept; the rest are closed.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, Callable, Hashable

KEEP = 4  # open things per thread: a few mosaics, or a texture and its DEM

_local = threading.local()
_shared: dict = {}  # read-only things every thread of the process may use at once (numpy textures, DEM grids)
_shared_lock = threading.Lock()


def cached(key: Hashable, open_it: Callable[[], Any]) -> Any:
    """The thing ``open_it()`` opens, opened once per worker thread for ``key`` and kept.

    Args:
        key: what identifies it (e.g. a MosaicSpec); hashable.
        open_it: opens it; called only when this thread has none for ``key``.

    Returns:
        The kept object. The least recently used beyond KEEP is closed (its ``close()``, if any).
    """
    store: OrderedDict = getattr(_local, "store", None)
    if store is None:
        store = _local.store = OrderedDict()
    if key in store:
        store.move_to_end(key)
        return store[key]
    value = store[key] = open_it()
    while len(store) > KEEP:
        _, old = store.popitem(last=False)
        getattr(old, "close", lambda: None)()
    return value


def shared(key: Hashable, open_it: Callable[[], Any]) -> Any:
    """Like :func:`cached`, but one per process for every thread: only for what is never written after it is
    opened (a texture's arrays, a DEM's grid). At most KEEP are kept.

    Args:
        key: what identifies it; hashable.
        open_it: builds it, once per process (under a lock: threads asking at once wait for the first).

    Returns:
        The kept object.
    """
    with _shared_lock:
        if key not in _shared:
            while len(_shared) >= KEEP:
                _shared.pop(next(iter(_shared)))
            _shared[key] = open_it()
        return _shared[key]


def clear() -> None:
    """Close and forget what this thread keeps (tests)."""
    store = getattr(_local, "store", None) or {}
    for value in store.values():
        getattr(value, "close", lambda: None)()
    store.clear()
    with _shared_lock:
        _shared.clear()
