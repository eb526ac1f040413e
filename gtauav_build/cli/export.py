"""`gtauav export`: write a dataset, or a checkpoint, in other tools' formats."""

from __future__ import annotations

from pathlib import Path

import click

from .options import overwrite_option


@click.group()
def export() -> None:
    """Write a dataset or a checkpoint in another tool's format."""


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


@export.command("checkpoint", epilog="""\b
Example:
  gtauav export checkpoint RUN/best.pt --format game4loc --out best-game4loc.pth
""")
@click.argument("checkpoint", type=click.Path(dir_okay=False, exists=True, path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["game4loc"]), default="game4loc", show_default=True,
              help="game4loc: the official DesModel's state dict (model.* or model1.* / model2.*, logit_scale), "
                   "which Game4Loc's eval_gta.py and Sample4Geo load.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="The .pth to write.")
@overwrite_option
def checkpoint(checkpoint, fmt, out, overwrite):
    """A `gtauav train` checkpoint in another code's layout (prints the file and the timm model to build)."""
    from ..learn.model import export_release

    cfg = export_release(checkpoint, out, overwrite)
    click.echo(f"{out}  (timm {cfg['backbone']}, img_size {cfg['img_size']}, "
               f"{'separate' if cfg.get('separate_weights') else 'shared'} weights)")
