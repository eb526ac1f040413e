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
