"""The `gtauav` command group."""

from __future__ import annotations

import click

from ..log import configure
from ..version import __version__
from .options import Group

EPILOG = """\b
Typical session:
  gtauav tile mosaic.tif DATASET --zooms 4-7
  gtauav pair DATASET --poses poses.csv --pos 0.39 --semi 0.14
  gtauav demo --out demo-run
"""


@click.group(cls=Group, epilog=EPILOG, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="gtauav")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (repeatable).")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors on stderr; no progress bars.")
def cli(verbose: int, quiet: bool) -> None:
    """Build and score UAV visual geo-localization benchmarks (GTA-UAV / Game4Loc style).

    Every command works on one DATASET directory; see docs/formats.md.
    """
    configure(-1 if quiet else verbose)


def _register() -> None:
    from . import (
        bench,
        demo,
        evaluate,
        export,
        importer,
        index,
        localize,
        locate,
        pair,
        poses,
        render,
        show,
        synth,
        tile,
        track,
        train,
        validate,
    )

    cli.add_command(tile.tile)
    cli.add_command(pair.pair)
    cli.add_command(synth.synth)
    cli.add_command(render.render)
    cli.add_command(train.train)
    cli.add_command(evaluate.evaluate)
    cli.add_command(localize.localize)
    cli.add_command(index.index)
    cli.add_command(locate.locate)
    cli.add_command(track.track)
    cli.add_command(export.export)
    cli.add_command(importer.import_)
    cli.add_command(poses.poses)
    cli.add_command(show.show)
    cli.add_command(validate.validate)
    cli.add_command(demo.demo)
    cli.add_command(bench.bench)


_register()


def main() -> None:
    """The `gtauav` executable: the command group, then an exit that skips the interpreter's teardown.

    Once a command is done (its files committed, atexit handlers run, output flushed), tearing down the modules
    of a process that loaded torch pages in its libraries' destructors: `import torch` alone ends 120 MB above its
    peak (531 -> 652 MB resident), localize on 180 photos 1,130 MB where its work peaked at 1,010. Nothing is
    left to do by then, so the process ends there (os._exit), as a C program returning from main would.
    """
    import atexit
    import os
    import sys
    import threading

    code = 0
    try:
        cli(prog_name="gtauav")
    except SystemExit as done:  # click ends every run with one (a message, not a number: printed, as Python does)
        code = done.code or 0
        if not isinstance(code, int):
            print(code, file=sys.stderr)
            code = 1
    for thread in threading.enumerate():  # what a normal exit waits for first
        if thread is not threading.main_thread() and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()  # then logging's flush, temporary folders: what a normal exit runs next
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (gtauav ... | head): nothing more can reach it
            code = code or 1
    os._exit(code)
