"""`gtauav index`: a dataset's tiles embedded once, into the gallery `gtauav locate` and `gtauav track` search."""

from __future__ import annotations

from pathlib import Path

import click

from ..learn import EMBED_BATCH
from .options import (
    cluster_from,
    dask_options,
    device_callback,
    model_from_options,
    model_options,
    overwrite_option,
    precision_option,
)

INDEX_EXAMPLES = """\b
Examples:
  gtauav index DATASET --backbone tf_efficientnet_lite0 --pretrained --out INDEX
  gtauav index DATASET --checkpoint RUN/best.pt --out INDEX --search hnsw     # millions of tiles
"""


@click.command("index", epilog=INDEX_EXAMPLES)
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@model_options
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="The index folder.")
@click.option("--search", type=click.Choice(["auto", "exact", "hnsw"]), default="auto", show_default=True,
              help="exact (faiss's flat index when installed, else numpy) or an HNSW graph (faiss); auto: exact "
                   "below 4 million tiles (docs/locate.md has the measurements).")
@click.option("--batch-size", type=click.IntRange(1, 4096), default=EMBED_BATCH, show_default=True)
@click.option("--device", default=None, callback=device_callback, help="torch device (default: cuda when available).")
@precision_option
@dask_options
@overwrite_option
def index(dataset, checkpoint, backbone, pretrained, hub, weights, img_size, seed, out, search, batch_size, device,
          precision, dask, dask_scheduler_file, dask_dashboard, overwrite):
    """Embed every tile of DATASET once into a gallery index that `gtauav locate` searches."""
    from ..cluster.executor import SERIAL
    from ..locate.index import build_index
    from ..log import get_logger
    from ..tables.reports import INDEX_JSON

    model = model_from_options(backbone, pretrained, hub, weights, img_size, seed)
    with cluster_from(dask, dask_scheduler_file, dask_dashboard, here=SERIAL) as executor:  # else: shards there
        rec = build_index(dataset, out, model=model, checkpoint=checkpoint, search=search, overwrite=overwrite,
                          batch_size=batch_size, device=device, precision=precision, executor=executor)
    get_logger("index").info(f"{rec['tiles']} tiles, {rec['embedding_dim']}-d, search {rec['search']}; "
                             f"embedded in {rec['seconds_embed']:.1f} s")
    click.echo(str(Path(out) / INDEX_JSON))
