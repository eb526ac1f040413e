"""Memory a phase has freed, handed back to the operating system.

glibc's malloc keeps freed blocks of a long phase (embedding's activations, a million
polygons) in the process, fragmented, so the resident size of the next phase stacks on
them. malloc_trim returns what can be returned (elsewhere it does nothing), and Arrow's
memory pool is asked to return its unused pages too.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import sys


def give_back_freed() -> None:
    """Collect garbage and hand the freed heap back to the system (glibc only: a no-op elsewhere)."""
    gc.collect()
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        libc = None
    trim = getattr(libc, "malloc_trim", None)
    if trim is not None:
        trim(0)
    pyarrow = sys.modules.get("pyarrow")  # Arrow's own pool (mimalloc) keeps its freed pages as well
    if pyarrow is not None:
        pyarrow.default_memory_pool().release_unused()
