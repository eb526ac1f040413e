"""What a worker opens once and keeps: textures, DEM grids, models (per process), matchers (per thread).

Tasks carry plain specs; a worker builds what a spec names on first use and
keeps it for the tasks after. :func:`shared` keeps read-only things once per
process; :func:`cached` keeps one per thread, for what holds per-thread state
(a feature detector and its tile cache). The few most recently used are kept.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, Callable, Hashable

KEEP = 4  # open things per thread: a few mosaics, or a texture and its DEM

_local = threading.local()
_shared: dict = {}  # read-only things every thread of the process may use at once (numpy textures, DEM grids)
_shared_lock = threading.Lock()


def cached(key: Hashable, open_it: Callable[[], Any], still_good: Callable[[Any], bool] = lambda value: True) -> Any:
    """The thing ``open_it()`` opens, opened once per worker thread for ``key`` and kept.

    Args:
        key: what identifies it; hashable.
        open_it: opens it; called only when this thread has none for ``key``, or the kept one is stale.
        still_good: whether the kept one may serve (e.g. it belongs to this run); if not, it is replaced.

    Returns:
        The kept object. The least recently used beyond KEEP is closed (its ``close()``, if any).
    """
    store: OrderedDict = getattr(_local, "store", None)
    if store is None:
        store = _local.store = OrderedDict()
    if key in store and still_good(store[key]):
        store.move_to_end(key)
        return store[key]
    if key in store:
        getattr(store.pop(key), "close", lambda: None)()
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


def forget(*keys: Hashable) -> None:
    """Drop what :func:`shared` keeps under ``keys`` (a coordinator done with a texture it built for its own
    threads gives the memory back)."""
    with _shared_lock:
        for key in keys:
            _shared.pop(key, None)


def clear() -> None:
    """Close and forget what this thread keeps (tests)."""
    store = getattr(_local, "store", None) or {}
    for value in store.values():
        getattr(value, "close", lambda: None)()
    store.clear()
    with _shared_lock:
        _shared.clear()
