"""`gtauav bench ablation`: grid parsing, verdicts against hand-worked numbers, resume, outputs."""

import json
import math
import shutil

import numpy as np
import pytest

from gtauav_build.bench import ablation as A
from gtauav_build.errors import UsageError
from gtauav_build.tables.reports import ABLATION, Report

from .conftest import invoke


def test_grid_parsing_and_errors():
    assert A.parse_grid(None, quick=True) == ["baseline", "loss=infonce", "sampling=random"]
    assert A.parse_grid(None, quick=False) == ["baseline", "loss=wi1", "loss=wi20", "loss=infonce", "loss=triplet",
                                               "sampling=geo", "sampling=mined", "sampling=random", "pairs=pos"]
    # the baseline's own value is the baseline, and repeats collapse
    assert A.parse_grid("loss=wi5,pairs=pos,pairs=pos", quick=False) == ["baseline", "pairs=pos"]
    with pytest.raises(UsageError, match="FACTOR one of loss, sampling, pairs"):
        A.parse_grid("optimizer=sgd", quick=False)
    with pytest.raises(UsageError, match="loss takes wi5, wi1, wi20, infonce, triplet"):
        A.parse_grid("loss=focal", quick=False)
    with pytest.raises(UsageError, match="whole numbers"):
        A.parse_seeds("0,one")
    with pytest.raises(UsageError, match="distinct"):
        A.parse_seeds("1,1")
    assert A.config_settings("loss=infonce") == {"loss": "infonce", "sampler": "mes",
                                                 "train_pairs": "positive+semipositive"}
    assert A.config_settings("baseline")["k"] == 5.0 and A.config_settings("loss=wi20")["k"] == 20.0


def test_effect_and_verdict_by_hand():
    base = np.array([0.30, 0.32, 0.28])
    # differences 0.10, 0.12, 0.08: mean 0.10, sd 0.02, se 0.02 / sqrt(3) = 0.01155 -> 0.10 > 2 se
    e = A.effect(base, base - [0.10, 0.12, 0.08], "recall@1")
    assert e["mean"] == pytest.approx(0.10) and e["std"] == pytest.approx(0.02)
    assert e["se"] == pytest.approx(0.02 / math.sqrt(3)) and e["verdict"] == "holds"
    # differences 0.05, -0.04, 0.02: mean 0.01, sd 0.0458, se 0.0265 -> within noise
    assert A.effect(base, base - [0.05, -0.04, 0.02], "ap")["verdict"] == "within noise"
    assert A.effect(base, base + [0.10, 0.12, 0.08], "ap")["verdict"] == "reversed"
    # Dis@1: lower is better, so an alternative 30 m further away is an effect of +30 for the baseline
    e = A.effect(np.array([200.0, 210.0]), np.array([230.0, 239.0]), "dis@1")
    assert e["mean"] == pytest.approx(29.5) and e["verdict"] == "holds"
    assert A.effect(base[:1], base[:1] - 0.5, "ap")["verdict"] == "within noise"  # one seed: never a verdict


@pytest.mark.slow
def test_ablation_grid_writes_tables_and_resumes(small_dataset, tmp_path, monkeypatch):
    recipe = A.Recipe(backbone="mobilenetv3_small_100", pretrained=False, freeze=-1, img_size=48, batch_size=16,
                      lr=1e-3, steps=3)
    out = tmp_path / "abl"
    configs = ["baseline", "sampling=random"]
    summary = A.run_ablation(small_dataset, out, configs, [0, 1], recipe)
    runs = Report(out, ABLATION).table("runs.parquet").to_pylist()  # its declared types (tables/reports.py)
    assert sorted((r["config"], r["seed"]) for r in runs) == [("baseline", 0), ("baseline", 1),
                                                             ("sampling=random", 0), ("sampling=random", 1)]
    counts = A.train_pair_counts(small_dataset)
    for r in runs:
        assert r["steps"] >= 1 and r["epochs"] == max(1, round(3 * 16 / counts["positive+semipositive"]))
        assert r["sampler"] == ("random" if r["config"] == "sampling=random" else "mes")
        assert 0 <= r["recall@1"] <= 1 and r["images_per_s"] > 0
        scored = json.loads((A.run_dir(out, r["config"], r["seed"]) / "eval" / "metrics.json").read_text())
        assert scored["metrics"]["ap"] == r["ap"]
    # the summary's effect is baseline minus config, paired by seed, from the runs table itself
    by = {(r["config"], r["seed"]): r for r in runs}
    diff = [by["baseline", s]["ap"] - by["sampling=random", s]["ap"] for s in (0, 1)]
    assert summary["effects"]["sampling=random"]["ap"]["mean"] == pytest.approx(np.mean(diff))
    text = (out / "summary.md").read_text()
    assert "mutually exclusive sampling beats random batches" in text and (out / "ablation.png").stat().st_size > 0
    # the steps each run took are what the summary reports, not the budget (a run takes whole epochs)
    assert summary["steps"]["baseline"] == sorted({by["baseline", s]["steps"] for s in (0, 1)})
    assert "budget of 3 optimizer steps" in text and f"took {by['baseline', 0]['steps']}" in text
    # a rerun trains nothing: every run has its result.json
    monkeypatch.setattr(A, "one_run", lambda *a, **k: pytest.fail("a finished run was redone"))
    A.run_ablation(small_dataset, out, configs, [0, 1], recipe)
    monkeypatch.undo()
    _held_out_queries_are_scored_not_trained(small_dataset, out, configs, recipe, tmp_path, monkeypatch)
    # a grid whose dataset was paired again since is refused, not mixed (#24 item 6)
    grid = json.loads((out / "grid.json").read_text())
    grid["train_data"]["pairs"]["sampled_sha256"] = "0" * 64  # what another pairing leaves in grid.json's place
    (out / "grid.json").write_text(json.dumps(grid))
    with pytest.raises(UsageError, match="trained on other pairs .pairs.parquet changed"):
        A.run_ablation(small_dataset, out, configs, [0, 1], recipe)


def _held_out_queries_are_scored_not_trained(small_dataset, out, configs, recipe, tmp_path, monkeypatch):
    """--holdout: the same poses paired again, every one a test query, scored by each trained run without
    training it again; the effects on them are paired by seed like the dataset's own."""
    import pyarrow.compute as pc

    from gtauav_build.dataset import Dataset

    hold = tmp_path / "hold"
    shutil.copytree(small_dataset, hold)
    poses = small_dataset.parent / "poses.csv"
    assert invoke("-q", "pair", hold, "--poses", poses, "--seed", "5", "--test-fraction", "1",
                  "--overwrite").exit_code == 0
    with pytest.raises(UsageError, match="same pairs and queries"):
        A.run_ablation(small_dataset, out, configs, [0, 1], recipe, holdout=small_dataset)
    monkeypatch.setattr("gtauav_build.learn.train.train", lambda *a, **k: pytest.fail("a trained run was retrained"))
    summary = A.run_ablation(small_dataset, out, configs, [0, 1], recipe, holdout=hold)
    pairs = Dataset(hold).read("pairs", ["query_id", "label", "split"])
    positive = pc.and_(pc.equal(pairs["label"], "positive"), pc.equal(pairs["split"], "test"))
    n_held = len(pc.unique(pairs.filter(positive)["query_id"]))  # eval scores the queries with a positive
    runs = Report(out, ABLATION).table("runs.parquet").to_pylist()
    assert all(r["holdout_queries"] == n_held > r["queries"] for r in runs)
    assert summary["holdout_queries"] == n_held and "holdout_data" not in runs[0]
    by = {(r["config"], r["seed"]): r for r in runs}
    diff = [by["baseline", s]["holdout_ap"] - by["sampling=random", s]["holdout_ap"] for s in (0, 1)]
    assert summary["effects"]["sampling=random"]["holdout_ap"]["mean"] == pytest.approx(np.mean(diff))
    scored = json.loads((A.run_dir(out, "baseline", 1) / "eval-holdout" / "metrics.json").read_text())
    assert scored["metrics"]["ap"] == by["baseline", 1]["holdout_ap"]
    text = (out / "summary.md").read_text()
    assert f"Scored on the held-out queries ({n_held})" in text
    assert text.count(" m |") == 2 * len(configs)  # Dis@1 in metres in both tables
    monkeypatch.setattr(A, "one_run", lambda *a, **k: pytest.fail("a run scored on these queries was redone"))
    A.run_ablation(small_dataset, out, configs, [0, 1], recipe, holdout=hold)
    monkeypatch.undo()


def test_ablation_cli_refuses_bad_input(small_dataset, tmp_path):
    r = invoke("bench", "ablation", small_dataset, "--out", tmp_path / "a", "--grid", "loss=focal")
    assert r.exit_code == 2 and "loss takes" in r.output
    r = invoke("bench", "ablation", small_dataset, "--out", tmp_path / "a", "--seeds", "x")
    assert r.exit_code == 2 and "--seeds" in r.output
    empty = tmp_path / "empty"
    empty.mkdir()
    r = invoke("bench", "ablation", empty, "--out", tmp_path / "a", "--quick")
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert not (tmp_path / "a").exists()
