"""`gtauav train`: weighted-InfoNCE with mutually exclusive sampling on a timm encoder."""

from __future__ import annotations

from pathlib import Path

import click

from ..tables.labels import LABEL_SETS
from .options import (
    Finite,
    device_callback,
    hub_option,
    img_size_option,
    overwrite_option,
    precision_choice,
    renamed,
    weights_option,
)

EXAMPLES = """\b
Examples:
  gtauav train DATASET --out RUN
  gtauav train DATASET --out RUN --backbone tf_efficientnet_lite0 --pretrained --freeze 3   # ImageNet, offline
  gtauav train DATASET --out RUN --backbone convnext_atto --img-size 128 --epochs 10 --batch-size 64
  gtauav train DATASET --out RUN --loss infonce --sampler random
  gtauav train DATASET --out RUN --sampler mined          # batches of the model's hard negatives, mined each epoch
  gtauav train DATASET --out RUN --resume
  gtauav train DATASET --out RUN --recipe game4loc-cross               # the paper's settings (a GPU, a network)
  gtauav train DATASET --out RUN --recipe game4loc-cross --batch-size 256 --grad-cache 32   # 256 on a small GPU
  torchrun --nproc-per-node 2 -m gtauav_build.cli train DATASET --out RUN
"""


@click.command(epilog=EXAMPLES)
@renamed("--workers", "--loader-workers", type=click.IntRange(0))
@renamed("--sampling", "--sampler", type=click.Choice(["mutually-exclusive", "geo", "random"]),
         callback=lambda ctx, param, value: {"mutually-exclusive": "mes"}.get(value, value))
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Run folder.")
@click.option("--backbone", default="mobilenetv3_small_100", show_default=True, help="Any timm model name.")
@img_size_option("The square input size.")
@click.option("--separate-weights", is_flag=True, help="One backbone per view instead of shared weights.")
@click.option("--pretrained/--no-pretrained", default=False,
              help="Start from ImageNet weights that install with the project (no network): "
                   "tf_efficientnet_lite0 (lite1, lite2 with the `pretrained` extra).")
@hub_option(off_switch=True)
@weights_option("Backbone weights to start from: ")
@click.option("--freeze", type=click.IntRange(-1), default=-1, show_default=True,
              help="Freeze the stem and the first N stages (-1: train every layer); faster on CPU.")
@click.option("--loss", type=click.Choice(["weighted-infonce", "infonce", "triplet"]), default="weighted-infonce",
              show_default=True)
@click.option("--k", type=Finite(0, None, min_open=True), default=5.0, show_default=True, help="alpha = sigmoid(k * IoU).")
@click.option("--temperature", type=Finite(0, None, min_open=True), default=1.0, show_default=True,
              help="Initial (learnable) temperature.")
@click.option("--train-pairs", type=click.Choice(list(LABEL_SETS)),
              default="positive+semipositive", show_default=True)
@click.option("--sampler", type=click.Choice(["mes", "geo", "mined", "random"]), default="mes", show_default=True,
              help="Batches: mes, mutually exclusive (no drone image or tile twice, no member paired with "
                   "another's tile); geo, mes batches of geographic neighbours; mined, mes batches of the "
                   "tiles the model confuses, mined at each epoch's start; random, plain shuffled batches.")
@click.option("--epochs", type=click.IntRange(1), default=5, show_default=True)
@click.option("--batch-size", type=click.IntRange(2), default=64, show_default=True, help="Global batch size.")
@click.option("--lr", type=Finite(0, None, min_open=True), default=1e-4, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--eval-every", type=click.IntRange(0), default=1, show_default=True,
              help="Evaluate on the test split every N epochs (0: never).")
@click.option("--no-augment", is_flag=True, help="Turn off flips, rotations and colour jitter.")
@click.option("--device", default=None, callback=device_callback, help="torch device (default: cuda when available).")
@click.option("--loader-workers", type=click.IntRange(0), default=0, show_default=True,
              help="DataLoader processes that decode and augment batches (0: in this process, with one image "
                   "cache; as fast as workers on 2 CPU cores, see docs/training.md). Workers help where cores "
                   "are idle, e.g. beside a GPU.")
@click.option("--recipe", type=click.Choice(["game4loc-cross", "game4loc-same"]), default=None,
              help="The official Game4Loc settings (ViT-B/16 RoPE at 384 px from timm's hub, batch 64, lr 1e-4, "
                   "k 5, clip 100, 0.1 warm-up epoch, mixed precision; 5 epochs cross-area, 20 same-area) for "
                   "every option not given; each value is logged and recorded (docs/training.md).")
@click.option("--label-smoothing", type=Finite(0, 1, max_open=True), default=0.0, show_default=True,
              help="Mix each InfoNCE target row with the uniform one (the official InfoNCE: 0.1; the recipe sets "
                   "it for --loss infonce).")
@click.option("--clip", type=Finite(0, None, min_open=True), default=5.0, show_default=True,
              help="Gradient norm clipping.")
@click.option("--warmup-epochs", type=Finite(0, None), default=0.5, show_default=True,
              help="Linear warm-up, in (fractional) epochs, before the cosine decay.")
@precision_choice("Autocast precision of the backbones (the loss is fp32 always); auto: bf16 on GPUs that have it "
                  "(fp16 on others), fp32 on the CPU; fp16 scales the loss. Five paired seeds of the quick demo "
                  "trained to fp32's accuracy in either (docs/training.md, \"Precision\").")
@click.option("--grad-checkpointing", is_flag=True,
              help="timm's activation checkpointing: less memory for about a third more compute.")
@click.option("--grad-cache", type=click.IntRange(0), default=0, show_default=True, metavar="CHUNK",
              help="Embed the batch CHUNK pairs at a time (gradient cache): a big contrastive batch in the memory "
                   "of a small one, with the same gradient. Exact for LayerNorm models (ViT, ConvNeXt) and frozen "
                   "BatchNorm; train-mode BatchNorm sees the chunk's statistics instead of the batch's. 0: off.")
@click.option("--resume", is_flag=True, help="Continue the run in --out after an interruption.")
@overwrite_option
def train(dataset, out, recipe, resume, overwrite, no_augment, weights, **options):
    """Train a retrieval encoder on DATASET's train pairs; checkpoints in --out (last.pt, best.pt)."""
    import functools

    from ..evaluate.run import quick_metrics
    from ..learn.recipes import apply_recipe
    from ..learn.train import TrainOptions
    from ..learn.train import train as run
    from ..log import get_logger, log_summary
    from ..tables.reports import BEST_PT

    ctx = click.get_current_context()
    explicit = {n for n in options if ctx.get_parameter_source(n) == click.core.ParameterSource.COMMANDLINE}
    options, lines = apply_recipe(recipe, options, explicit)
    for line in lines:
        get_logger("train").info(line)
    opts = TrainOptions(**options, weights=str(weights) if weights else None, augment=not no_augment)
    result = run(dataset, out, opts, resume=resume, overwrite=overwrite,
                 evaluator=functools.partial(quick_metrics, dataset))
    log_summary("train", result)
    click.echo(str(Path(result.out) / BEST_PT))
