"""The README's first command, end to end on the quick configuration (fine-tuned 5 epochs instead of
20, to keep the suite short: fine-tuned R@1 16.67% and AP 27.99% against zero-shot 11.11% and 16.71%
when measured; 31.48% R@1 at 20)."""

import json

import pyarrow.parquet as pq
import pytest

from .conftest import invoke


@pytest.mark.slow
def test_quick_demo_runs_the_pipeline_and_fine_tuning_helps(tmp_path):
    out = tmp_path / "demo"
    r = invoke(*["-q", "demo", "--out", str(out), "--quick", "--epochs", "5"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    ds = out / "dataset"
    assert s["dataset"]["tiles"] == pq.read_table(ds / "tiles.parquet").num_rows == len(list((ds / "satellite").iterdir()))
    assert s["dataset"]["queries"] == pq.read_table(ds / "queries.parquet").num_rows == 600
    assert len(list((ds / "drone" / "images").iterdir())) == 600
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
    # localization refines the fine-tuned ranking: metres where the top-1 tile is right, a lower Dis@1 overall
    loc = s["localization"]
    rows = pq.read_table(out / "localization" / "localized.parquet").to_pylist()
    assert loc["queries"] == len(rows) == models["fine_tuned"]["queries"]
    assert loc["top1_positive_median_m"] < 5.0
    assert loc["dis@1_retrieval_m"] == pytest.approx(models["fine_tuned"]["dis@1"])
    assert loc["dis@1_refined_m"] < loc["dis@1_retrieval_m"] / 2
