"""A dataset that cannot lie: a changed mosaic, rebuilt tiles and interrupted stages are named, not trusted."""

import json

import pyarrow.parquet as pq
import pytest

from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
from gtauav_build.tables.manifest import file_fingerprint

from .conftest import invoke, smooth_rgb, write_geotiff


@pytest.fixture
def paired(tmp_path):
    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(256, 256, seed=1), x0=1000.0, y0=5000.0, res=(2.0, 2.0))
    ds = tmp_path / "ds"
    assert invoke("-q", "tile", src, ds, "--zooms", "1-3", "--tile-size", "64").exit_code == 0
    poses = tmp_path / "poses.csv"
    write_poses(poses, sample_poses((1000, 4488, 1512, 5000), 40, seed=1, ranges=PoseRanges(alt=(60, 120))))
    assert invoke("-q", "pair", ds, "--poses", poses).exit_code == 0
    return src, ds, poses


def test_a_regenerated_mosaic_is_not_up_to_date(paired, tmp_path):
    src, ds, _ = paired
    before = file_fingerprint(src)
    write_geotiff(src, smooth_rgb(256, 256, seed=2), x0=1000.0, y0=5000.0, res=(2.0, 2.0))  # same name, size, grid
    after = file_fingerprint(src)
    assert after["size"] == before["size"] and after["sampled_sha256"] != before["sampled_sha256"]
    r = invoke("tile", src, ds, "--zooms", "1-3", "--tile-size", "64")
    assert r.exit_code == 1 and "has changed since it was tiled" in r.output and "--overwrite" in r.output
    # a copy with a new mtime but the same bytes is the same mosaic
    write_geotiff(src, smooth_rgb(256, 256, seed=1), x0=1000.0, y0=5000.0, res=(2.0, 2.0))
    r = invoke("-q", "tile", src, ds, "--zooms", "1-3", "--tile-size", "64")
    assert r.exit_code == 0, r.output


def test_retiling_makes_pairs_stale_for_every_reader(paired, tmp_path):
    src, ds, poses = paired
    assert invoke("-q", "tile", src, ds, "--zooms", "1-3", "--tile-size", "64", "--overwrite").exit_code == 0
    man = json.loads((ds / "dataset.json").read_text())
    assert man["pairing"]["status"] == "stale"
    qid = pq.read_table(ds / "queries.parquet").column("query_id")[0].as_py()
    for args in (["train", ds, "--out", tmp_path / "run", "--epochs", "1"],
                 ["eval", ds, "--embeddings", tmp_path, "--out", tmp_path / "rep"],
                 ["export", "game4loc", ds],
                 ["show", "query", ds, qid, "--out", tmp_path / "q.png"],
                 ["show", "stats", ds, "--out", tmp_path / "st"]):
        r = invoke(*args)
        assert r.exit_code == 1 and "its pairs are stale (the tiles were rebuilt with --overwrite)" in r.output, args
        assert f"gtauav pair {ds} --poses {poses} --overwrite" in r.output
    r = invoke("validate", ds)
    assert r.exit_code == 1 and "stale" in r.output
    assert invoke("-q", "pair", ds, "--poses", poses, "--overwrite").exit_code == 0
    man = json.loads((ds / "dataset.json").read_text())
    assert man["pairing"]["status"] == "complete" and man["pairing"]["tiles_version"] == man["tiles"]["version"]


def test_pairs_of_another_tiling_and_unfinished_stages_are_refused(paired, tmp_path):
    src, ds, poses = paired
    path = ds / "dataset.json"
    man = json.loads(path.read_text())
    man["tiles"]["version"] = "0" * 32  # tiles rebuilt by a run that never marked the pairs (killed)
    path.write_text(json.dumps(man))
    r = invoke("eval", ds, "--embeddings", tmp_path, "--out", tmp_path / "rep")
    assert r.exit_code == 1 and "stale (the tiles were rebuilt after pairing)" in r.output
    man["tiles"]["status"] = "in-progress"
    path.write_text(json.dumps(man))
    r = invoke("eval", ds, "--embeddings", tmp_path, "--out", tmp_path / "rep")
    assert r.exit_code == 1 and "tiling is unfinished" in r.output


def test_hostile_inputs_end_in_one_line(paired, tmp_path):
    src, ds, _ = paired
    header_only = tmp_path / "h.csv"
    header_only.write_text("image,x,y,alt,roll,pitch,yaw,hfov,vfov,width,height\n")
    r = invoke("pair", ds, "--poses", header_only, "--overwrite")
    assert r.exit_code == 1 and "has a header but no pose rows" in r.output
    r = invoke("tile", src, tmp_path / "x", "--bounds", "0", "0", "inf", "100")
    assert r.exit_code == 2 and "finite" in r.output
    import numpy as np

    emb = tmp_path / "emb"
    emb.mkdir()
    np.save(emb / "queries.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(emb / "gallery.npy", np.zeros((3, 4), np.float32))
    r = invoke("eval", ds, "--embeddings", emb, "--out", tmp_path / "r")
    assert r.exit_code == 1 and "queries.npy: not a numeric .npy array" in r.output
    (emb / "queries.npy").write_text("1,2,3")
    r = invoke("eval", ds, "--embeddings", emb, "--out", tmp_path / "r")
    assert r.exit_code == 1 and "queries.npy" in r.output and "Traceback" not in r.output
    import pyarrow as pa

    (emb / "queries.npy").unlink()
    pq.write_table(pa.table({"id": ["a"], "embedding": ["text"]}), emb / "queries.parquet")
    r = invoke("eval", ds, "--embeddings", emb, "--out", tmp_path / "r")
    assert r.exit_code == 1 and "column 'embedding' is string" in r.output


def test_a_read_only_or_full_disk_is_one_line(paired, tmp_path, monkeypatch):
    """The kernel's answer on a read-only or full file system, at the first write (root ignores chmod, so the
    error is injected where every writer commits: the rename of its temporary file)."""
    import errno
    import os

    src, _, _ = paired
    for code, hint in ((errno.EROFS, "read-only"), (errno.ENOSPC, "disk is full")):
        def refuse(a, b, code=code):
            raise OSError(code, os.strerror(code), str(b))

        monkeypatch.setattr("gtauav_build.tables.atomic.os.replace", refuse)
        r = invoke("tile", src, tmp_path / f"ds{code}", "--zooms", "1", "--tile-size", "64")
        assert r.exit_code == 1 and "Traceback" not in r.output and hint in r.output
        assert str(tmp_path / f"ds{code}") in r.output  # the path it could not write
        assert not list((tmp_path / f"ds{code}").rglob("*.part-*"))  # no temporary left behind


def test_an_interrupted_eval_overwrite_leaves_no_mixed_report(paired, tmp_path, monkeypatch):
    import numpy as np

    _, ds, _ = paired
    emb = tmp_path / "emb"
    emb.mkdir()
    nq, nt = pq.read_table(ds / "queries.parquet").num_rows, pq.read_table(ds / "tiles.parquet").num_rows
    rng = np.random.default_rng(0)
    np.save(emb / "queries.npy", rng.standard_normal((nq, 8)).astype(np.float32))
    np.save(emb / "gallery.npy", rng.standard_normal((nt, 8)).astype(np.float32))
    out = tmp_path / "rep"
    assert invoke("-q", "eval", ds, "--embeddings", emb, "--out", out).exit_code == 0
    # bad input on --overwrite loses nothing
    r = invoke("-q", "eval", ds, "--embeddings", emb, "--out", out, "--overwrite", "--queries-from", "nope")
    assert r.exit_code == 1 and (out / "metrics.json").exists()
    # killed while writing the new report: no metrics.json stands beside the half-written tables
    monkeypatch.setattr("gtauav_build.evaluate.run.write_report", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    r = invoke("-q", "eval", ds, "--embeddings", emb, "--out", out, "--overwrite")
    assert r.exit_code != 0 and not (out / "metrics.json").exists()
    monkeypatch.undo()
    r = invoke("-q", "eval", ds, "--embeddings", emb, "--out", out)  # the rerun needs no --overwrite
    assert r.exit_code == 0 and (out / "metrics.json").exists()


def test_an_interrupted_pair_is_refused_by_readers_and_redone(paired, tmp_path, monkeypatch):
    import os

    import gtauav_build.pairing.outputs as outputs

    _, ds, poses = paired
    before = {f: (ds / f).read_bytes() for f in ("queries.parquet", "pairs.parquet", "dataset.json")}

    def die_writing(*a, **k):
        raise KeyboardInterrupt  # killed while the tables stream to their temporaries

    monkeypatch.setattr(outputs.PairTables, "add_queries", die_writing)
    assert invoke("-q", "pair", ds, "--poses", poses, "--overwrite").exit_code != 0
    monkeypatch.undo()
    assert {f: (ds / f).read_bytes() for f in before} == before  # nothing replaced, no temporary left
    assert not [f for f in os.listdir(ds) if ".part-" in f]

    real = os.replace

    def die_at_pairs(src, dst):
        if str(dst).endswith("pairs.parquet"):
            raise KeyboardInterrupt  # killed between the tables' renames
        return real(src, dst)

    monkeypatch.setattr(os, "replace", die_at_pairs)
    assert invoke("-q", "pair", ds, "--poses", poses, "--overwrite").exit_code != 0
    monkeypatch.undo()
    r = invoke("eval", ds, "--embeddings", tmp_path, "--out", tmp_path / "rep")
    assert r.exit_code == 1 and "pairing was interrupted" in r.output
    r = invoke("pair", ds, "--poses", poses)  # the same arguments: redone, and said so
    assert r.exit_code == 0 and "previous pairing was interrupted" in r.output
    man = json.loads((ds / "dataset.json").read_text())
    assert man["pairing"]["status"] == "complete" and len(man["pairing"]["poses_fingerprint"]["sampled_sha256"]) == 64
