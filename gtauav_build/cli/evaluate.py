"""`gtauav eval`: score a model or precomputed embeddings on a dataset."""

from __future__ import annotations

from pathlib import Path

import click

from ..learn import EMBED_BATCH
from ..tables.labels import LABEL_SETS
from .options import (
    Finite,
    cluster_from,
    dask_options,
    device_callback,
    model_from_options,
    model_source_options,
    overwrite_option,
    precision_option,
    renamed,
    zooms_callback,
)

EXAMPLES = """\b
Examples:
  gtauav eval DATASET --checkpoint RUN/best.pt --out report/
  gtauav eval DATASET --embeddings emb/ --out report/ --positives positive+semipositive
  gtauav eval DATASET --checkpoint RUN/best.pt --out r/ --gallery test-area --gallery-zooms 5-7
  gtauav eval DATASET --backbone tf_efficientnet_lite0 --pretrained --out zero-shot/   # no training at all
  gtauav eval DATASET --backbone tf_efficientnet_lite0 --pretrained --queries-from all --out flight/   # your own flight
"""


@click.command("eval", epilog=EXAMPLES)
@renamed("--split", "--queries-from")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@model_source_options
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Report folder.")
@click.option("--queries-from", default="test", show_default=True,
              help="Score the queries of this split (test, train); 'all': every query of the dataset (e.g. your own "
                   "flight).")
@click.option("--positives", type=click.Choice(list(LABEL_SETS)), default="positive",
              show_default=True, help="Which pairs count as correct retrievals.")
@click.option("--gallery", type=click.Choice(["all", "test-area"]), default="all", show_default=True)
@click.option("--gallery-zooms", callback=zooms_callback, default=None, help="Only tiles of these levels.")
@click.option("--query-location", type=click.Choice(["footprint", "camera"]), default="footprint", show_default=True,
              help="Measure distances from the footprint centre (GTA-UAV) or the point under the camera.")
@click.option("--sdm-scale", type=Finite(0, None, min_open=True), default=0.001, show_default=True,
              help="s in exp(-s d), per metre.")
@click.option("--batch-size", type=click.IntRange(1, 4096), default=EMBED_BATCH, show_default=True,
              help="Images per batch when embedding.")
@click.option("--device", default=None, callback=device_callback, help="torch device (default: cuda when available, else cpu).")
@precision_option
@dask_options
@overwrite_option
def evaluate(dataset, checkpoint, embeddings, backbone, pretrained, hub, weights, img_size, seed, out, queries_from, positives,
             gallery, gallery_zooms, query_location,
             sdm_scale, batch_size, device, precision, dask, dask_scheduler_file, dask_dashboard, overwrite):
    """Recall@K, AP, SDM@K, Dis@K and metre-level accuracy of retrieval on DATASET."""
    from ..cluster.executor import SERIAL
    from ..evaluate.run import EvalOptions
    from ..evaluate.run import evaluate as run
    from ..log import get_logger
    from ..tables.reports import REPORT_MD

    opts = EvalOptions(split=queries_from, positives=positives, gallery=gallery, gallery_zooms=gallery_zooms,
                       query_location=query_location, sdm_scale=sdm_scale, batch_size=batch_size, device=device,
                       precision=precision)
    model = model_from_options(backbone, pretrained, hub, weights, img_size, seed)
    with cluster_from(dask, dask_scheduler_file, dask_dashboard, here=SERIAL) as executor:  # else: shards there
        result = run(dataset, out, opts, embeddings=embeddings, checkpoint=checkpoint, overwrite=overwrite, model=model,
                     executor=executor)
    m = result["metrics"]
    get_logger("eval").info(
        f"{m['queries']} queries, {m['gallery']} tiles: R@1 {100 * m['recall@1']:.2f}%  R@5 {100 * m['recall@5']:.2f}%  "
        f"AP {100 * m['ap']:.2f}%  SDM@3 {100 * m['sdm@3']:.2f}%  Dis@1 {m['dis@1']:.1f} m"
    )
    click.echo(str(Path(out) / REPORT_MD))
