"""`gtauav demo`: the whole pipeline on an embedded default."""

from __future__ import annotations

from pathlib import Path

import click

from .options import top_k_option


@click.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("demo-run"), show_default=True,
              help="Folder for the demo's mosaic and dataset.")
@click.option("--quick", is_flag=True, help="A smaller world, for a fast look.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--epochs", type=click.IntRange(1, 1000), default=None,
              help="Fine-tuning epochs (default: the recipe's 20, which the README's figures come from).")
@click.option("--world", type=click.Choice(["1", "2"]), default="2", show_default=True,
              help="2: the second-generation world, its views rendered in 3D under their own suns and the satellite "
                   "side a true ortho under another; 1: the flat first world (the figures before 0.2).")
@click.option("--satellite-season", type=click.Choice(["summer", "autumn", "winter", "snow", "spring"]),
              default="summer", show_default=True,
              help="--world 2: draw the satellite side in this season (the views stay in summer): a cross-season "
                   "benchmark.")
@top_k_option("view by the localization (the README's figures: the default)")
@click.option("--overwrite", is_flag=True, help="Rebuild from scratch instead of resuming.")
def demo(out, quick, seed, epochs, world, satellite_season, top_k, overwrite):
    """Build a small synthetic world and run the pipeline on it.

    \b
    Example:
      gtauav demo --out demo-run --quick
    """
    from ..pipeline.demo import run_demo

    summary = run_demo(out, quick=quick, seed=seed, overwrite=overwrite, epochs=epochs, world=int(world), top_k=top_k,
                       satellite_season=satellite_season)
    for line in summary["lines"]:
        click.echo(line)
