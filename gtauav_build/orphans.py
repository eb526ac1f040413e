"""Pool workers that die with their parent.

A process pool's workers wait on their task queue; when the parent is killed
(kill -9, the OOM killer) nothing tells them, and they linger for good with
their memory, and with them multiprocessing's resource tracker. A worker that
calls :func:`die_with_parent` (the pool's initializer) watches its parent's pid
from a daemon thread and exits as soon as the parent is gone (it is then
re-parented, so getppid() changes).
"""

from __future__ import annotations

import os
import threading
import time

POLL_SECONDS = 0.5


def die_with_parent() -> None:
    """Start the watchdog in this (worker) process: exit at once when the parent process is gone."""
    parent = os.getppid()

    def watch():
        while True:
            time.sleep(POLL_SECONDS)
            if os.getppid() != parent:
                os._exit(1)  # no cleanup to run: the parent that would use our results is gone

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()
