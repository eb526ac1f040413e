"""stdout carries only results, for every command: conftest.invoke checks each successful run (check_stdout),
and here every command is checked to be run by some test through it."""

import re
from pathlib import Path

import click
import pytest

from gtauav_build.cli.main import cli

from .conftest import check_stdout, command_of

TESTS = Path(__file__).parent


def leaf_commands(group=cli, prefix=()):
    for name, c in group.commands.items():
        if isinstance(c, click.Group):
            yield from leaf_commands(c, prefix + (name,))
        else:
            yield " ".join(prefix + (name,))


def test_every_command_is_run_by_a_test_through_the_checking_invoke():
    text = "\n".join(p.read_text() for p in TESTS.glob("test_*.py"))
    calls = re.findall(r"invoke\(\*?\[?((?:\s*\"[^\"]*\",?)+)", text)  # the literal words each invoke( starts with
    seen = {command_of(re.findall(r"\"([^\"]*)\"", words)) for words in calls}
    missing = sorted(set(leaf_commands()) - seen)
    assert not missing, f"no test runs these commands through conftest.invoke: {missing}"


class _Result:
    def __init__(self, stdout, stderr=""):
        self.stdout, self.stderr = stdout, stderr


@pytest.mark.parametrize("stdout", ["12 tiles; 0.1 s\n{out}\n", "", "ds: 12 tiles\n"])
def test_the_check_catches_a_log_line_a_summary_or_nothing_on_stdout(tmp_path, stdout):
    out = tmp_path / "tiles.parquet"
    out.write_text("")
    check_stdout(["tile", "m.tif", "ds"], _Result(f"{out}\n", "12 tiles; 0.1 s\n"))  # the path alone passes
    with pytest.raises(AssertionError):
        check_stdout(["-q", "tile", "m.tif", "ds"], _Result(stdout.format(out=out), "12 tiles; 0.1 s\n"))


def test_synth_map_prints_the_world_it_wrote(tmp_path):
    from .conftest import invoke

    r = invoke("synth", "map", tmp_path / "w.tif", "--size", "64", "--seed", "1", "--dem-out", tmp_path / "d.tif")
    assert r.exit_code == 0 and r.stdout.split() == [str(tmp_path / "w.tif"), str(tmp_path / "d.tif")]
    # --dem is the terrain a command reads (#38); synth map's old spelling of its output still works, with a warning
    r = invoke("synth", "map", tmp_path / "v.tif", "--size", "64", "--seed", "1", "--dem", tmp_path / "e.tif")
    assert r.exit_code == 0 and r.stdout.split() == [str(tmp_path / "v.tif"), str(tmp_path / "e.tif")]
    assert "--dem is deprecated; it is --dem-out" in r.stderr


def test_the_executable_ends_with_clicks_exit_codes_and_its_output_flushed(tmp_path):
    """cli/main.py main() ends the process without the interpreter's teardown (os._exit): the exit code is still
    click's (0, 2 for usage, 1 for data) and what was printed reaches the pipe."""
    import subprocess
    import sys

    def run(*args):
        return subprocess.run([sys.executable, "-m", "gtauav_build.cli", *args], capture_output=True, text=True,
                              timeout=120)

    ok = run("--version")
    assert ok.returncode == 0 and ok.stdout.startswith("gtauav, version")
    usage = run("tile", "--bogus")
    assert usage.returncode == 2 and "No such option '--bogus'" in usage.stderr and not usage.stdout
    data = run("validate", str(tmp_path))
    assert data.returncode == 1 and "dataset.json not found" in data.stderr
