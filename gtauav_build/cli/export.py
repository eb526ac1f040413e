"""`gtauav export`: write a dataset in other tools' formats."""

from __future__ import annotations

from pathlib import Path

import click

from .options import overwrite_option


@click.group()
def export() -> None:
    """Write a dataset in another tool's format."""


@export.command("game4loc", epilog="""\b
Example:
  gtauav export game4loc DATASET            # DATASET/same-area-drone2sate-{train,test}.json
  gtauav export game4loc DATASET --out meta/ --overwrite
""")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for the meta files (default: DATASET, beside drone/ and satellite/ as GTA-UAV has them).")
@overwrite_option
def game4loc(dataset, out, overwrite):
    """The official GTA-UAV meta files ({same|cross}-area-drone2sate-{train|test}.json)."""
    from ..interop.game4loc import export_game4loc

    for path in export_game4loc(dataset, out, overwrite=overwrite):
        click.echo(str(path))
