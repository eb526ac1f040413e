"""A real interruption: kill -9 mid-way, rerun, and get exactly the clean result."""

import os
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest

from gtauav_build.synth.mosaic import write_mosaic

GTAUAV = [sys.executable, "-m", "gtauav_build.cli"]


@pytest.mark.slow
def test_kill_minus_nine_then_rerun_finishes_cleanly(tmp_path):
    src = write_mosaic(tmp_path / "m.tif", size=2048, gsd=0.5, seed=5)
    args = ["-q", "tile", str(src), None, "--zooms", "2-5", "--tile-size", "128", "--workers", "1"]
    clean = tmp_path / "clean"
    subprocess.run(GTAUAV + [a if a else str(clean) for a in args], check=True)

    ds = tmp_path / "ds"
    proc = subprocess.Popen(GTAUAV + [a if a else str(ds) for a in args])
    sat = ds / "satellite"
    deadline = time.time() + 60
    while time.time() < deadline and not (sat.is_dir() and len(os.listdir(sat)) > 200):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (ds / "tiles.parquet").exists(), "the run finished before it could be killed"

    subprocess.run(GTAUAV + [a if a else str(ds) for a in args], check=True)
    names = sorted(os.listdir(clean / "satellite"))
    assert sorted(os.listdir(sat)) == names
    for n in names:
        assert (sat / n).read_bytes() == (clean / "satellite" / n).read_bytes(), n
    assert pq.read_table(ds / "tiles.parquet").equals(pq.read_table(clean / "tiles.parquet"))
