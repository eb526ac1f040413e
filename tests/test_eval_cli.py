"""gtauav eval with precomputed embeddings: an oracle scores perfectly; bad embeddings are refused."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses
from gtauav_build.tiles.pyramid import TileOptions, build_pyramid
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke, smooth_rgb, write_geotiff


@pytest.fixture(scope="module")
def paired(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    src = write_geotiff(tmp / "m.tif", smooth_rgb(512, 512), x0=1000.0, y0=5000.0, res=(2.0, 2.0))
    ds = tmp / "ds"
    with open_mosaic(src) as m:
        build_pyramid(m, ds, TileOptions(zooms=[2, 3, 4], tile_size=64, offsets=[0, 32]))
    poses = tmp / "poses.csv"
    write_poses(poses, sample_poses((1000, 3976, 2024, 5000), 300, seed=2, ranges=PoseRanges(alt=(60, 250))))
    assert invoke("-q", "pair", ds, "--poses", poses).exit_code == 0
    return ds


def oracle(ds, folder, fmt="npy", noise=0.0):
    """Gallery: random unit vectors; query: the vector of its best-IoU positive tile."""
    q = pq.read_table(ds / "queries.parquet")
    t = pq.read_table(ds / "tiles.parquet")
    p = pq.read_table(ds / "pairs.parquet").to_pylist()
    rng = np.random.default_rng(0)
    ge = rng.standard_normal((t.num_rows, 32)).astype(np.float32)
    tix = {k: i for i, k in enumerate(t.column("tile_id").to_pylist())}
    best = {}
    for r in p:
        if r["label"] == "positive" and r["iou"] > best.get(r["query_id"], (0, None))[0]:
            best[r["query_id"]] = (r["iou"], r["tile_id"])
    qids = q.column("query_id").to_pylist()
    qe = np.stack([ge[tix[best[k][1]]] if k in best else rng.standard_normal(32) for k in qids]).astype(np.float32)
    qe += noise * rng.standard_normal(qe.shape).astype(np.float32)
    folder.mkdir(exist_ok=True)
    if fmt == "npy":
        np.save(folder / "queries.npy", qe)
        np.save(folder / "gallery.npy", ge)
    else:
        pq.write_table(pa.table({"id": qids, "embedding": qe.tolist()}), folder / "queries.parquet")
        pq.write_table(pa.table({"id": t.column("tile_id").to_pylist(), "embedding": ge.tolist()}), folder / "gallery.parquet")
    return best


@pytest.mark.parametrize("fmt", ["npy", "parquet"])
def test_oracle_embeddings_score_perfectly(paired, tmp_path, fmt):
    best = oracle(paired, tmp_path / "emb", fmt)
    out = tmp_path / "report"
    r = invoke("-q", "eval", paired, "--embeddings", tmp_path / "emb", "--out", out)
    assert r.exit_code == 0, r.output
    res = json.loads((out / "metrics.json").read_text())
    m = res["metrics"]
    assert m["recall@1"] == 1.0 and m["ap"] > 0.3
    # Dis@1: distance from each test query's location to its best tile, computed from the tables
    q = {r["query_id"]: r for r in pq.read_table(paired / "queries.parquet").to_pylist()}
    t = {r["tile_id"]: r for r in pq.read_table(paired / "tiles.parquet").to_pylist()}
    tests = [k for k, r in q.items() if r["split"] == "test" and k in best]
    d = [np.hypot(q[k]["loc_x"] - t[best[k][1]]["center_x"], q[k]["loc_y"] - t[best[k][1]]["center_y"]) for k in tests]
    assert m["queries"] == len(tests)
    assert m["dis@1"] == pytest.approx(np.mean(d))
    n_test = sum(r["split"] == "test" for r in q.values())
    assert res["queries_left_out"]["no positive in the gallery"] == n_test - len(tests)
    per = pq.read_table(out / "per_query.parquet")
    assert per.num_rows == len(tests) and set(per.column("first_positive_rank").to_pylist()) == {1}
    assert (out / "report.md").read_text().count("| all |") == 1
    png = (out / "plots" / "accuracy_vs_distance.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_eval_refuses_bad_embeddings(paired, tmp_path):
    emb = tmp_path / "emb"
    oracle(paired, emb, "parquet")
    t = pq.read_table(emb / "gallery.parquet")
    pq.write_table(t.slice(0, t.num_rows - 3), emb / "gallery.parquet")
    r = invoke("-q", "eval", paired, "--embeddings", emb, "--out", tmp_path / "r1")
    assert r.exit_code == 1 and "have no embedding, e.g." in r.output
    emb2 = tmp_path / "emb2"
    oracle(paired, emb2, "npy")
    np.save(emb2 / "gallery.npy", np.load(emb2 / "gallery.npy")[:, :16])
    r = invoke("-q", "eval", paired, "--embeddings", emb2, "--out", tmp_path / "r2")
    assert r.exit_code == 1 and "32-d but gallery ones 16-d" in r.output
    g = np.load(emb2 / "queries.npy")
    g[3, 0] = np.nan
    np.save(emb2 / "queries.npy", g)
    r = invoke("-q", "eval", paired, "--embeddings", emb2, "--out", tmp_path / "r3")
    assert r.exit_code == 1 and "NaN" in r.output
    r = invoke("-q", "eval", paired, "--embeddings", emb, "--out", tmp_path / "r4", "--queries-from", "val")
    assert r.exit_code == 1 and "'val' split has no query" in r.output
    assert not (tmp_path / "r4").exists()
