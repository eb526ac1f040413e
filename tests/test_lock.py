"""One writer at a time: a second process is refused at once, naming the holder; a killed holder frees the lock."""

import os
import signal
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from gtauav_build.errors import DatasetError
from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
from gtauav_build.tables.lock import locked, reader_lock, writer_lock
from gtauav_build.tiles.pyramid import TileOptions, build_pyramid
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke, smooth_rgb, write_geotiff

HOLD = """
import sys, time
from gtauav_build.tables.lock import writer_lock
with writer_lock(sys.argv[1], "holder-under-test"):
    print("held", flush=True)
    time.sleep(120)
"""


@pytest.fixture
def tiled(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(256, 256), x0=1000.0, y0=5000.0, res=(2.0, 2.0))
    ds = tmp_path / "ds"
    with open_mosaic(src) as m:
        build_pyramid(m, ds, TileOptions(zooms=[1, 2, 3], tile_size=64))
    poses = tmp_path / "poses.csv"
    write_poses(poses, sample_poses((1000, 4488, 1512, 5000), 40, seed=1, ranges=PoseRanges(alt=(60, 120))))
    return ds, poses


def test_a_second_writer_is_refused_and_a_killed_one_frees_the_lock(tiled):
    ds, poses = tiled
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(ds)], stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(__file__)))
    try:
        assert holder.stdout.readline().strip() == "held"
        r = invoke("pair", ds, "--poses", poses)
        assert r.exit_code == 1 and f"pid {holder.pid}: holder-under-test" in r.output and "Traceback" not in r.output
        assert not (ds / "pairs.parquet").exists()  # nothing was written beside the holder
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    (ds / "pairs.part-deadbeef.parquet").write_bytes(b"half a table")  # what a writer killed mid-write leaves
    r = invoke("-q", "pair", ds, "--poses", poses)  # the kernel dropped the dead holder's lock
    assert r.exit_code == 0, r.output
    assert not list(ds.glob("*.part-*"))
    assert pq.read_table(ds / "pairs.parquet").num_rows > 0


def test_the_lock_is_reentrant_in_one_process_and_released_after(tmp_path):
    with writer_lock(tmp_path, "outer"):
        with writer_lock(tmp_path, "inner"):
            pass
        assert "outer" in (tmp_path / ".gtauav.lock").read_text()
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(DatasetError, match="another gtauav command is writing it"):
            with writer_lock(tmp_path):
                pass
    finally:
        holder.kill()
        holder.wait()


HOLD_READ = """
import sys, time
from gtauav_build.tables.lock import reader_lock
with reader_lock(sys.argv[1], "reader-under-test"):
    print("held", flush=True)
    time.sleep(120)
"""


def _hold(script, folder):
    holder = subprocess.Popen([sys.executable, "-c", script, str(folder)], stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(__file__)))
    assert holder.stdout.readline().strip() == "held"
    return holder


def test_readers_share_a_dataset_and_keep_writers_out(tiled, tmp_path):
    """#24 item 5: a command reading a dataset (train, eval, ...) keeps `pair --overwrite` from replacing
    its tables meanwhile; readers share; a writer keeps readers out."""
    from gtauav_build.evaluate.run import EvalOptions, evaluate
    from gtauav_build.learn.train import TrainOptions, train

    ds, poses = tiled
    assert invoke("-q", "pair", ds, "--poses", poses).exit_code == 0
    before = (ds / "pairs.parquet").stat().st_mtime_ns
    reader = _hold(HOLD_READ, ds)
    try:
        r = invoke("pair", ds, "--poses", poses, "--overwrite")
        assert r.exit_code == 1 and f"being read by pid {reader.pid}: reader-under-test" in r.output
        assert "Traceback" not in r.output and (ds / "pairs.parquet").stat().st_mtime_ns == before
        with reader_lock(ds, "a second reader"):  # readers share
            pass
    finally:
        reader.kill()
        reader.wait()
    writer = _hold(HOLD, ds)
    try:
        with pytest.raises(DatasetError, match=f"is writing it .pid {writer.pid}: holder-under-test"):
            evaluate(ds, tmp_path / "ev", EvalOptions())
        with pytest.raises(DatasetError, match="is writing it"):
            train(ds, tmp_path / "run", TrainOptions())
        assert not (tmp_path / "ev").exists() and not (tmp_path / "run").exists()
        r = invoke("validate", ds)  # validate writes flags and its report into the dataset: a writer
        assert r.exit_code == 1 and "is writing it" in r.output and not (ds / "flags.parquet").exists()
    finally:
        writer.kill()
        writer.wait()
    r = invoke("-q", "pair", ds, "--poses", poses, "--overwrite")  # the dead reader's line is no obstacle
    assert r.exit_code == 0, r.output


def test_a_reader_upgrades_in_process_and_locked_checks_its_names(tmp_path):
    with reader_lock(tmp_path, "reads"):
        with writer_lock(tmp_path, "then writes"):
            assert "then writes" in (tmp_path / ".gtauav.lock").read_text()
        assert (tmp_path / ".gtauav.lock").read_text() == ""
    with pytest.raises(TypeError, match="no parameter dataset"):
        @locked("out", reads=("dataset",))
        def renamed(out, data):  # a renamed parameter would otherwise run unlocked
            pass
