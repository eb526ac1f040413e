"""`gtauav bench ablation`: a seeded grid of training runs that differ in one factor each."""

from __future__ import annotations

from pathlib import Path

import click

from .options import overwrite_option

EXAMPLES = """\b
Examples:
  gtauav bench ablation DATASET --out ABL --quick                       # baseline, infonce, random; 3 seeds
  gtauav bench ablation DATASET --out ABL --grid loss=wi1,loss=wi20 --seeds 0,1,2
  gtauav bench ablation DATASET --out ABL --jobs 4                       # one run per GPU, 4 at a time
  gtauav bench ablation Q/dataset --out ABL --quick --grid sampling=mined --holdout Q/holdout-1000/dataset
\b
Factors and values (baseline first): loss wi5|wi1|wi20|infonce|triplet,
sampling mes|geo|mined|random, pairs pos+semi|pos.
"""


@click.group()
def bench():
    """Benchmarks of the method itself on a dataset."""


@bench.command(epilog=EXAMPLES)
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for the runs, runs.parquet, summary.md and ablation.png; a rerun resumes.")
@click.option("--grid", default=None,
              help="Comma list of FACTOR=VALUE configs beside the baseline (default: every other value; "
                   "with --quick: loss=infonce,sampling=random).")
@click.option("--seeds", default="0,1,2", show_default=True, help="Comma list of seeds.")
@click.option("--quick", is_flag=True, help="The small grid and a 270-step budget per run (fits a 2-core machine).")
@click.option("--steps", type=click.IntRange(1), default=None,
              help="Optimizer steps per run (default 270 with --quick, else 800).")
@click.option("--jobs", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Runs side by side: one per GPU where there are GPUs, else CPU processes sharing the cores.")
@click.option("--holdout", type=click.Path(file_okay=False, exists=True, path_type=Path), default=None,
              help="A second paired dataset whose test queries every run is scored on too, with its own verdicts "
                   "(e.g. more views of the same world: benchmarks/holdout_views.py); runs already trained are "
                   "only scored.")
@overwrite_option
def ablation(dataset, out, grid, seeds, quick, steps, jobs, holdout, overwrite):
    """Train and score a grid of configs on DATASET; print the verdict per claim of the paper."""
    from dataclasses import replace

    from ..bench.ablation import CLAIMS, FULL, QUICK, parse_grid, parse_seeds, run_ablation
    from ..tables.reports import SUMMARY_MD

    configs = parse_grid(grid, quick)
    seed_list = parse_seeds(seeds)
    recipe = QUICK if quick else FULL
    if steps is not None:
        recipe = replace(recipe, steps=steps)
    summary = run_ablation(dataset, out, configs, seed_list, recipe, jobs=jobs, overwrite=overwrite, holdout=holdout)
    for config in configs[1:]:
        e = summary["effects"][config]
        line = (f"{CLAIMS[config]}: R@1 {100 * e['recall@1']['mean']:+.1f} ({e['recall@1']['verdict']}), "
                f"AP {100 * e['ap']['mean']:+.1f} ({e['ap']['verdict']})")
        if "holdout_ap" in e:
            line += (f"; held out: R@1 {100 * e['holdout_recall@1']['mean']:+.1f} "
                     f"({e['holdout_recall@1']['verdict']}), AP {100 * e['holdout_ap']['mean']:+.1f} "
                     f"({e['holdout_ap']['verdict']})")
        click.echo(line)
    click.echo(str(Path(out) / SUMMARY_MD))
