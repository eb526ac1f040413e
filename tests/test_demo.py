"""The README's first command, end to end on the quick configuration."""

import json

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from gtauav_build.cli.main import cli


@pytest.mark.slow
def test_quick_demo_runs_the_pipeline_and_training_helps(tmp_path):
    out = tmp_path / "demo"
    r = CliRunner().invoke(cli, ["-q", "demo", "--out", str(out), "--quick"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    ds = out / "dataset"
    assert s["dataset"]["tiles"] == pq.read_table(ds / "tiles.parquet").num_rows == len(list((ds / "satellite").iterdir()))
    assert s["dataset"]["queries"] == pq.read_table(ds / "queries.parquet").num_rows == 600
    assert len(list((ds / "drone" / "images").iterdir())) == 600
    assert s["dataset"]["pairs"] == pq.read_table(ds / "pairs.parquet").num_rows
    for name in ("trained", "baseline"):
        m = json.loads((out / f"report-{name}" / "metrics.json").read_text())["metrics"]
        assert s[name]["recall@1"] == m["recall@1"] and s[name]["queries"] == m["queries"] > 50
    # seeded and tolerant: the trained model beats the untrained one on AP and R@5
    assert s["trained"]["ap"] > s["baseline"]["ap"] and s["trained"]["recall@5"] > s["baseline"]["recall@5"]
    assert "R@1" in r.output and "baseline" in r.output
