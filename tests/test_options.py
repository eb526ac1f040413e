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


def test_an_old_spelling_works_for_a_release_with_a_warning(caplog):
    import click
    from click.testing import CliRunner

    from gtauav_build.cli.options import renamed

    @click.command()
    @renamed("--split", "--queries-from")
    @click.option("--queries-from", default="test")
    def cmd(queries_from):
        click.echo(queries_from)

    r = CliRunner().invoke(cmd, ["--split", "all"])
    assert r.exit_code == 0 and r.stdout.strip() == "all" and "--split is deprecated" in caplog.text
    assert CliRunner().invoke(cmd, []).stdout.strip() == "test"
    r = CliRunner().invoke(cmd, ["--split", "all", "--queries-from", "train"])
    assert r.exit_code == 2 and "give --queries-from only" in r.output
    assert "--split" not in CliRunner().invoke(cmd, ["--help"]).stdout


def _command(name: str):
    """The click command `gtauav NAME` (words of a group and its command)."""
    from gtauav_build.cli.main import cli

    cmd = cli
    for word in name.split():
        cmd = cmd.commands[word]
    return cmd


def test_one_meaning_per_option_name_across_commands():
    """--split is the same-area/cross-area rule wherever it is shown; --workers counts jobs at once everywhere."""
    from .test_stdout import leaf_commands

    for name in leaf_commands():
        for p in _command(name).params:
            if "--split" in getattr(p, "opts", []) and not p.hidden:
                assert set(p.type.choices) == {"same-area", "cross-area"}, name
            if "--workers" in getattr(p, "opts", []) and not p.hidden:
                assert p.default is None and "at once (default: one per core, at most 8)" in p.help, name


# Options whose name is shared by commands that give it different defaults, each with the reason (#38: the same
# default for the same option everywhere, or a different name). A new divergence fails the test below.
DIFFERENT_DEFAULTS = {
    "--alt": "synth poses draws a survey's altitude range, synth flight one video's height",
    "--batch-size": "train's is the training batch, the others' the embedding batch (docs/training.md)",
    "--format": "tile and import visloc write tiles (a DJI photo map is JPEG), export checkpoint a weights format",
    "--fps": "synth flight's is the video's frame rate, track's the frames it processes per second",
    "--hfov": "synth poses' stills and synth flight's video are drawn by two cameras (docs/synthetic.md)",
    "--size": "synth map's is the mosaic's side, synth flight's the frames' WIDTHxHEIGHT",
    "--style": "render's views are clean unless asked, synth flight's video looks like a real one",
    "--world": "synth map keeps the first world for old scripts; the demo shows the 3D one",
}


def test_an_option_name_has_one_default_in_every_command():
    """Among the commands that default it to a value (None means 'from the data' and is not a default)."""
    import click

    from .test_stdout import leaf_commands

    options = [(opt, command, p.default) for command in leaf_commands() for p in _command(command).params
               if isinstance(p, click.Option) and not p.hidden and not p.required and not p.is_flag for opt in p.opts]
    defaults = {}
    for name, command, default in options:
        if default is not None:
            defaults.setdefault(name, {}).setdefault(str(default), []).append(command)
    split = {name: d for name, d in defaults.items() if len(d) > 1 and name not in DIFFERENT_DEFAULTS}
    assert not split, split
    assert {name for name, d in defaults.items() if len(d) > 1} == set(DIFFERENT_DEFAULTS)  # no stale reason
    assert {str(d) for n, _, d in options if n == "--top-k"} == {"20"}
