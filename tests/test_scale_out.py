"""#28: tile and render on an executor (serial, local pool, Dask) write the same bytes as one process.

The reference is always the single-process path as it was before (the streaming
tiler, the local render threads); the stripe path and the cluster are checked
against it file by file with sha256, never against their own output.
"""

from __future__ import annotations

import hashlib
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gtauav_build.cluster.executor import Executor, TaskFailed
from gtauav_build.cluster.pools import open_executor
from gtauav_build.errors import DatasetError
from gtauav_build.tables.manifest import read_manifest
from gtauav_build.tiles import stripes
from gtauav_build.tiles.pyramid import TileOptions, tile_mosaic

from .conftest import invoke, smooth_rgb, write_geotiff


def digests(dataset: Path, folder: str = "satellite", table: str = "tiles.parquet") -> dict[str, str]:
    files = sorted((dataset / folder).iterdir()) + [dataset / table]
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def mosaics(root: Path) -> dict[str, tuple[Path, dict]]:
    """The matrix's mosaics: nodata edges, an alpha band, a size whose levels are 1:1 / 4:1 / 8:1 of the source,
    one whose levels are not an integer ratio (and finer than the source), one in degrees (--warp)."""
    rgb = smooth_rgb(520, 700, seed=5)
    edged = rgb.copy()
    edged[:90, :230] = 0
    edged[-40:, -300:] = 0
    alpha = np.full(rgb.shape[:2], 255, np.uint8)
    alpha[200:330, 100:640] = 0
    root.mkdir(parents=True, exist_ok=True)
    return {
        "nodata": (write_geotiff(root / "nodata.tif", edged, nodata=0), {}),
        "alpha": (write_geotiff(root / "alpha.tif", rgb, alpha=alpha), {}),
        "integer": (write_geotiff(root / "int.tif", smooth_rgb(512, 512, seed=6)), {}),  # z3: 1, z1: 4, z0: 8
        "fraction": (write_geotiff(root / "frac.tif", smooth_rgb(450, 610, seed=7)), {}),
        "degrees": (write_geotiff(root / "deg.tif", rgb, x0=15.0, y0=45.0, res=(2e-5, 2e-5), crs="EPSG:4326"),
                    {"warp": True}),
    }


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    return mosaics(tmp_path_factory.mktemp("matrix"))


def small_stripes(monkeypatch, pixels):
    """Stripes of a band or two: halos across several stripes, and several phases per chain."""
    monkeypatch.setattr(stripes, "STRIPE_PIXELS", pixels)
    monkeypatch.setattr(stripes, "FIRST_LEVEL_TILE_ROWS", 1)


SETTINGS = [dict(zooms=[0, 1, 2, 3], offsets=[0]), dict(zooms=[1, 2, 3, 4], offsets=[0, 32])]


@pytest.mark.parametrize("name", ["nodata", "alpha", "integer", "fraction", "degrees"])
def test_stripes_write_the_streaming_tilers_bytes(matrix, name, tmp_path, monkeypatch):
    """Small stripes (several phases, halos across stripes, intermediate levels) on a serial executor."""
    small_stripes(monkeypatch, 1 << 14)
    path, kw = matrix[name]
    for i, setting in enumerate(SETTINGS):
        opts = dict(tile_size=64, **setting)
        tile_mosaic(tmp_path / f"a{i}", path, TileOptions(**opts, workers=2), **kw)
        summary = tile_mosaic(tmp_path / f"b{i}", path, TileOptions(**opts), executor=Executor(), **kw)
        assert summary.stripes[0] > 8  # the stripes really were small
        assert digests(tmp_path / f"a{i}") == digests(tmp_path / f"b{i}")
        assert not (tmp_path / f"b{i}" / stripes.WORK_DIR).exists()  # markers removed once committed


def test_jpeg_and_webp_tiles_and_min_valid_are_the_same_too(matrix, tmp_path, monkeypatch):
    small_stripes(monkeypatch, 1 << 14)
    path, _ = matrix["nodata"]
    for fmt in ("jpg", "webp"):
        opts = dict(zooms=[2, 3], tile_size=64, offsets=[0, 16], fmt=fmt, min_valid=0.5)
        tile_mosaic(tmp_path / f"a{fmt}", path, TileOptions(**opts))
        tile_mosaic(tmp_path / f"b{fmt}", path, TileOptions(**opts), executor=Executor())
        assert digests(tmp_path / f"a{fmt}") == digests(tmp_path / f"b{fmt}")


class StopsAfter(Executor):
    """Runs tasks here, then dies like a killed coordinator after ``n`` of them."""

    def __init__(self, n):
        self.n, self.ran = n, 0

    def imap(self, fn, tasks, in_flight=None, label=str):
        for i, task in enumerate(tasks):
            if self.ran == self.n:
                raise KeyboardInterrupt
            self.ran += 1
            yield i, fn(task)


def test_an_interrupted_coordinator_reruns_only_the_missing_stripes(matrix, tmp_path, monkeypatch):
    small_stripes(monkeypatch, 1 << 14)
    path, _ = matrix["nodata"]
    opts = dict(zooms=[1, 2, 3], tile_size=64, offsets=[0, 32])
    tile_mosaic(tmp_path / "a", path, TileOptions(**opts))
    with pytest.raises(KeyboardInterrupt):
        tile_mosaic(tmp_path / "b", path, TileOptions(**opts), executor=StopsAfter(5))
    assert not (tmp_path / "b" / "tiles.parquet").exists()
    summary = tile_mosaic(tmp_path / "b", path, TileOptions(**opts), executor=Executor())
    run, kept, rerun = summary.stripes
    assert kept == 5 and run > 0 and rerun == 0
    assert digests(tmp_path / "a") == digests(tmp_path / "b")


def test_a_failing_stripe_is_one_line_and_commits_nothing(matrix, tmp_path, monkeypatch):
    small_stripes(monkeypatch, 1 << 14)
    real, calls = stripes.run_stripe, []

    def flaky(task):
        calls.append(task)
        if len(calls) == 3:
            raise ValueError("disk full\nsecond line")
        return real(task)

    monkeypatch.setattr(stripes, "run_stripe", flaky)
    path, _ = matrix["nodata"]
    with pytest.raises(TaskFailed) as err:
        tile_mosaic(tmp_path / "b", path, TileOptions(zooms=[2, 3], tile_size=64), executor=Executor())
    assert str(err.value) == f"{calls[2].label()}: ValueError: disk full second line"
    assert not (tmp_path / "b" / "tiles.parquet").exists()
    assert read_manifest(tmp_path / "b")["tiles"]["status"] != "complete"


def test_a_second_coordinator_is_refused_by_the_lock(matrix, tmp_path):
    """The first coordinator is another process (a lock is re-entrant within one)."""
    import subprocess
    import sys

    path, _ = matrix["nodata"]
    (tmp_path / "b").mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from gtauav_build.tables.lock import writer_lock\n"
         "with writer_lock(sys.argv[1], 'gtauav tile (the first coordinator)'):\n print('held', flush=True); "
         "time.sleep(60)", str(tmp_path / "b")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(DatasetError, match="first coordinator"):
            tile_mosaic(tmp_path / "b", path, TileOptions(zooms=[2]), executor=Executor())
    finally:
        holder.kill()
        holder.wait()


def test_dask_options_are_checked():
    r = invoke("tile", "m.tif", "ds", "--dask", "local:zero")
    assert r.exit_code == 2 and "local:N" in r.output
    r = invoke("tile", "m.tif", "ds", "--dask", "tcp://x:1", "--dask-dashboard")
    assert r.exit_code == 2 and "--dask-dashboard" in r.output


@pytest.mark.slow
def test_dask_local_cluster_tiles_and_renders_the_same_bytes(matrix, tmp_path, monkeypatch):
    """One local cluster of 2 worker processes, through the CLI: tiles, tiles.parquet and views equal the single
    process's. A worker killed mid-run is replaced; no byte changes, and only its stripe is cut again."""
    from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses

    small_stripes(monkeypatch, 1 << 13)
    path, _ = matrix["integer"]
    args = ["--zooms", "0-4", "--tile-size", "64", "--offset", "0", "--offset", "32"]
    assert invoke("-q", "tile", path, tmp_path / "a", *args).exit_code == 0
    assert invoke("-q", "tile", path, tmp_path / "b", *args, "--dask", "local:2").exit_code == 0
    assert digests(tmp_path / "a") == digests(tmp_path / "b")

    poses = tmp_path / "poses.csv"
    write_poses(poses, sample_poses((1000, 4488, 1512, 5000), 40, seed=2,
                                        ranges=PoseRanges(alt=(40, 90), width=64, height=48)))
    for ds, extra in ((tmp_path / "a", []), (tmp_path / "b", ["--dask", "local:2"])):
        r = invoke("-q", "render", ds, "--mosaic", path, "--poses", poses, "--style", "mild", *extra)
        assert r.exit_code == 0, r.output
    views = [digests(d, "drone/images", "drone/renders.parquet") for d in (tmp_path / "a", tmp_path / "b")]
    for v in views:  # compared below without the file times
        del v["renders.parquet"]
    assert len(views[0]) == 40 and views[0] == views[1]
    # the records equal too, but for each file's modification time (which two runs never share)
    records = [pq.read_table(d / "drone" / "renders.parquet").drop(["file_mtime_ns"]) for d in (tmp_path / "a",
                                                                                                tmp_path / "b")]
    assert records[0].equals(records[1])

    # a worker SIGKILLed once the first stripes are done
    with open_executor("local:2") as ex:
        victim = next(iter(ex.client.run(os.getpid).values()))
        work = tmp_path / "c" / stripes.WORK_DIR

        def kill_when_started():
            deadline = time.time() + 60
            while time.time() < deadline and not (work.is_dir() and any(work.glob("*.done.npz"))):
                time.sleep(0.005)
            os.kill(victim, signal.SIGKILL)

        killer = threading.Thread(target=kill_when_started)
        killer.start()
        summary = tile_mosaic(tmp_path / "c", path, TileOptions(zooms=[0, 1, 2, 3, 4], tile_size=64, offsets=[0, 32]),
                              executor=ex)
        killer.join()
    assert digests(tmp_path / "a") == digests(tmp_path / "c")
    # cut again: at most the stripes the dead worker held, running or finished but not yet collected (2 measured)
    assert summary.stripes[2] <= 3, summary.lines()


@pytest.fixture
def cluster_address():
    """One local cluster of 2 workers, which several commands connect to (workers load torch once, not per
    command)."""
    with open_executor("local:2") as ex:
        yield ex.client.scheduler.address


@pytest.mark.slow
def test_dask_embeds_and_matches_as_one_process_does(small_dataset, tmp_path, monkeypatch, cluster_address):
    """eval and index embed in shards on the cluster (a model built in memory reaches the workers as a checkpoint
    file); localize matches there. Embeddings, rankings and positions equal the single process's."""
    from gtauav_build.encode import shards

    monkeypatch.setattr(shards, "SHARD_BATCHES", 1)  # several shards of the 160 queries and the gallery
    model = ["--backbone", "resnet18", "--img-size", "32", "--batch-size", "32"]
    address = cluster_address
    for name, extra in (("one", []), ("dask", ["--dask", address])):
        r = invoke("-q", "eval", small_dataset, *model, "--out", tmp_path / f"eval-{name}", *extra)
        assert r.exit_code == 0, r.output
        r = invoke("-q", "index", small_dataset, *model, "--out", tmp_path / f"index-{name}", *extra)
        assert r.exit_code == 0, r.output
    for a, b in (("eval-one/per_query.parquet", "eval-dask/per_query.parquet"),
                 ("index-one/embeddings.npy", "index-dask/embeddings.npy")):
        assert hashlib.sha256((tmp_path / a).read_bytes()).digest() == hashlib.sha256((tmp_path / b).read_bytes()).digest()
    assert not (tmp_path / "eval-dask" / shards.WORK_DIR).exists() and not (tmp_path / "index-dask" / shards.WORK_DIR).exists()

    emb = tmp_path / "emb"  # localize from fixed embeddings: what differs is only where the matching runs
    emb.mkdir()
    queries = pq.read_table(small_dataset / "queries.parquet").column("query_id").to_pylist()
    tiles = pq.read_table(small_dataset / "tiles.parquet").column("tile_id").to_pylist()
    best = {}  # each query retrieves its best positive first, so most are matched and placed
    for p in pq.read_table(small_dataset / "pairs.parquet").to_pylist():
        if p["label"] == "positive" and p["iou"] > best.get(p["query_id"], (0, ""))[0]:
            best[p["query_id"]] = (p["iou"], p["tile_id"])
    g = np.load(tmp_path / "index-one" / "embeddings.npy")
    np.save(emb / "gallery.npy", g)
    np.save(emb / "queries.npy", g[[tiles.index(best[q][1]) if q in best else 0 for q in queries]])
    for name, extra in (("one", ["--workers", "2"]), ("dask", ["--dask", address])):
        r = invoke("-q", "localize", small_dataset, "--embeddings", emb, "--out", tmp_path / f"loc-{name}",
                   "--top-k", "2", *extra)
        assert r.exit_code == 0, r.output
    rows = [pq.read_table(tmp_path / f"loc-{n}" / "localized.parquet").drop(["seconds"]) for n in ("one", "dask")]
    assert sum(rows[0].column("localized").to_pylist()) >= 4  # some were matched and placed (8 of 32 measured)
    assert rows[0].equals(rows[1])
