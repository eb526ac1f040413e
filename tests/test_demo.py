"""The README's first command, end to end on the quick configuration: the second-generation world, views
rendered in 3D on its DSM under their own suns, the satellite side its true ortho under another (fine-tuned 5
epochs instead of 20 and localized against 3 tiles instead of 20, to keep the suite short; the README has the
figures of 20 and 20)."""

import json

import pyarrow.parquet as pq
import pytest

from .conftest import invoke


@pytest.mark.slow
def test_quick_demo_runs_the_pipeline_and_fine_tuning_helps(tmp_path):
    out = tmp_path / "demo"
    r = invoke(*["-q", "demo", "--out", str(out), "--quick", "--epochs", "5", "--top-k", "3"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    ds = out / "dataset"
    assert s["dataset"]["tiles"] == pq.read_table(ds / "tiles.parquet").num_rows == len(list((ds / "satellite").iterdir()))
    # a view whose rays leave the map (over a valley, the ground lies farther down) is refused, with its reason
    refused = (ds / "drone" / "render_rejects.csv").read_text().count("\n") - 1 if (ds / "drone" / "render_rejects.csv").exists() else 0
    views = len(list((ds / "drone" / "images").iterdir()))
    assert views + refused == 600 and views >= 590
    # and pairing refuses a pose whose footprint runs off the DEM (its reason in rejects.parquet)
    assert s["dataset"]["queries"] == pq.read_table(ds / "queries.parquet").num_rows >= views - 5
    assert s["dataset"]["pairs"] == pq.read_table(ds / "pairs.parquet").num_rows
    models = s["models"]
    assert list(models) == ["random_init", "zero_shot", "fine_tuned"]
    for name in models:
        report = json.loads((out / f"report-{name}" / "metrics.json").read_text())
        m = report["metrics"]
        assert models[name]["recall@1"] == m["recall@1"] and models[name]["queries"] == m["queries"] > 50
        assert report["model"]["init"]["kind"] == ("random" if name == "random_init" else "packaged")
    # seeded and tolerant: ImageNet features beat random ones, fine-tuning beats both (R@1 and AP)
    for metric in ("recall@1", "ap"):
        assert models["fine_tuned"][metric] > models["zero_shot"][metric] > models["random_init"][metric]
    assert all(h in r.output for h in ("R@1", "random init", "zero-shot", "fine-tuned", "localization"))
    # localization refines the fine-tuned ranking: metres where a view matches, a lower Dis@1 overall (small views
    # of fields and forest under another sun mostly do not match: the share localized is reported as it falls)
    loc = s["localization"]
    rows = pq.read_table(out / "localization" / "localized.parquet").to_pylist()
    assert loc["queries"] == len(rows) == models["fine_tuned"]["queries"] and loc["top_k"] == 3
    placed = sorted(r["error_m"] for r in rows if r["localized"])
    assert len(placed) >= 10 and placed[len(placed) // 2] < 5.0
    assert loc["dis@1_retrieval_m"] == pytest.approx(models["fine_tuned"]["dis@1"])
    assert loc["dis@1_refined_m"] < loc["dis@1_retrieval_m"]
    _held_out_views_are_other_views_over_the_same_tiles(ds)


def _held_out_views_are_other_views_over_the_same_tiles(ds):
    """benchmarks/holdout_views.py's dataset over the demo's world (pipeline/holdout.py): other poses, all in the
    test split, the same tiles; built once."""
    import pyarrow.compute as pc

    from gtauav_build.pipeline.holdout import holdout_views

    held = holdout_views(ds, 40)
    assert held == ds.parent / "holdout-40" / "dataset"
    tiles, held_tiles = (pq.read_table(d / "tiles.parquet").sort_by("tile_id") for d in (ds, held))
    columns = ["tile_id", "zoom", "minx", "maxy"]
    assert held_tiles.select(columns).equals(tiles.select(columns))
    queries = pq.read_table(held / "queries.parquet")
    assert 35 <= queries.num_rows <= 40 and pc.all(pc.equal(queries["split"], "test")).as_py()
    own = {tuple(p.values()) for p in pq.read_table(ds / "queries.parquet").select(["cam_x", "cam_y"]).to_pylist()}
    assert not own & {tuple(p.values()) for p in queries.select(["cam_x", "cam_y"]).to_pylist()}
    stamp = (held / "pairs.parquet").stat().st_mtime_ns
    assert holdout_views(ds, 40) == held and (held / "pairs.parquet").stat().st_mtime_ns == stamp
