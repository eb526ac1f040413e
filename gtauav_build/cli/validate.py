"""`gtauav validate`: check a built dataset."""

from __future__ import annotations

import sys
from pathlib import Path

import click


@click.command(epilog="""\b
Examples:
  gtauav validate DATASET
  gtauav validate DATASET --no-decode --report checks.json
  gtauav validate DATASET --localized loc/          # also: photos whose matched heading disagrees
  gtauav validate DATASET && gtauav pair DATASET --poses poses.csv --drop-flagged --overwrite
""")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--report", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON report path (default DATASET/validation.json).")
@click.option("--no-decode", is_flag=True, help="Check that images exist without decoding them (faster).")
@click.option("--texture-threshold", type=float, default=6.0, show_default=True,
              help="Flag views and tiles whose grey-level std (64 x 64 copy) is below this.")
@click.option("--localized", type=click.Path(file_okay=False, exists=True, path_type=Path), default=None,
              help="A `gtauav localize` report: also name the photos whose matched heading disagrees with their yaw.")
def validate(dataset, report, no_decode, texture_threshold, localized):
    """Files, geometry, labels, content and splits of DATASET; exit 1 when an error-level finding exists."""
    from ..dataset import Dataset
    from ..quality.validate import validate_and_record

    rep, path = validate_and_record(dataset, report, decode=not no_decode, texture_threshold=texture_threshold,
                                    localized=localized)
    for line in rep.lines():
        click.echo(line)
    click.echo(f"report: {path}; flags: {Dataset(dataset).table_path('flags')}")
    if rep.errors:
        sys.exit(1)
