"""The README's first command, end to end on the quick configuration."""

import json

import pyarrow.parquet as pq
from click.testing import CliRunner

from gtauav_build.cli.main import cli


def test_quick_demo_builds_a_consistent_dataset(tmp_path):
    out = tmp_path / "demo"
    r = CliRunner().invoke(cli, ["-q", "demo", "--out", str(out), "--quick"])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    ds = out / "dataset"
    assert summary["tiles"] == pq.read_table(ds / "tiles.parquet").num_rows == len(list((ds / "satellite").iterdir()))
    assert summary["queries"] == pq.read_table(ds / "queries.parquet").num_rows == 600
    pairs = pq.read_table(ds / "pairs.parquet")
    assert summary["pairs"] == pairs.num_rows
    assert summary["positive_pairs"] == pairs.column("label").to_pylist().count("positive") > 0
    assert "queries" in r.output and "pairs" in r.output
    # a second run resumes: same numbers
    r2 = CliRunner().invoke(cli, ["-q", "demo", "--out", str(out), "--quick"])
    assert r2.exit_code == 0
    assert json.loads((out / "summary.json").read_text()) == summary
