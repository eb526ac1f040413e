"""Option values that cannot be right are refused when parsed, naming the flag (exit 2), before any work."""

import pytest

from .conftest import invoke


@pytest.mark.parametrize("args,flag", [
    (["train", "DS", "--out", "R", "--k", "nan"], "--k"),
    (["train", "DS", "--out", "R", "--temperature", "0"], "--temperature"),
    (["train", "DS", "--out", "R", "--temperature", "-1"], "--temperature"),
    (["train", "DS", "--out", "R", "--lr", "nan"], "--lr"),
    (["train", "DS", "--out", "R", "--lr", "-1"], "--lr"),
    (["eval", "DS", "--embeddings", "DS", "--out", "R", "--batch-size", "0"], "--batch-size"),
    (["eval", "DS", "--embeddings", "DS", "--out", "R", "--batch-size", "-3"], "--batch-size"),
    (["eval", "DS", "--embeddings", "DS", "--out", "R", "--sdm-scale", "nan"], "--sdm-scale"),
    (["eval", "DS", "--embeddings", "DS", "--out", "R", "--sdm-scale", "-1"], "--sdm-scale"),
    (["locate", "DS", "DS", "--out", "R", "--radius", "nan"], "--radius"),
    (["locate", "DS", "DS", "--out", "R", "--altitude", "inf"], "--altitude"),
])
def test_bad_numbers_are_refused_at_parse_time(tmp_path, args, flag):
    (tmp_path / "DS").mkdir()
    r = invoke(*[str(tmp_path / a) if a in ("DS", "R") else a for a in args])
    assert r.exit_code == 2 and flag in r.output, r.output
    assert not (tmp_path / "R").exists()
