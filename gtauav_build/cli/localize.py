"""`gtauav localize`: positions in metres from retrieval plus feature matching."""

from __future__ import annotations

from pathlib import Path

import click

from ..learn import EMBED_BATCH
from ..matching.registry import DEFAULT_MATCHER
from .options import (
    cluster_from,
    dask_options,
    device_callback,
    matcher_options,
    model_from_options,
    model_source_options,
    overwrite_option,
    precision_option,
    renamed,
    top_k_option,
    workers_option,
    zooms_callback,
)

EXAMPLES = """\b
Examples:
  gtauav localize DATASET --checkpoint RUN/best.pt --out loc/
  gtauav localize DATASET --embeddings emb/ --out loc/ --top-k 10 --matcher akaze
  gtauav localize DATASET --checkpoint RUN/best.pt --out loc/ --query-location camera
  gtauav localize DATASET --checkpoint RUN/best.pt --out loc/ --dem dem.tif     # the camera's 3D pose (PnP)
  gtauav localize DATASET --backbone tf_efficientnet_lite0 --pretrained --queries-from all --top-k 20 --out loc/
  gtauav show localization DATASET 000042 --localized loc/ --out q.png
"""


@click.command("localize", epilog=EXAMPLES)
@renamed("--split", "--queries-from")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@model_source_options
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Report folder.")
@top_k_option("query")
@matcher_options(DEFAULT_MATCHER)
@click.option("--transform", type=click.Choice(["auto", "homography", "affine", "similarity"]), default="auto",
              show_default=True, help="Model fitted to the matches; auto: a similarity on a view the pose warped onto "
                                      "the ground, a homography on others (docs/localization.md has the measured choice).")
@click.option("--min-inliers", type=click.IntRange(4, None), default=None,
              help="Fewer inliers than this: the tile does not localize the query (default: the matcher's own, "
                   "12 for sift, 35 for xfeat; docs/localization.md).")
@click.option("--ratio", type=click.FloatRange(0.01, 1.0), default=None,
              help="Lowe's ratio test (default: the matcher's own, 0.8 for sift; none for xfeat and LightGlue).")
@click.option("--reproj-px", type=click.FloatRange(0.1, 50), default=3.0, show_default=True,
              help="Robust-fit inlier threshold, tile pixels.")
@click.option("--scale-tolerance", type=click.FloatRange(1.0, 100, min_open=True), default=2.0, show_default=True,
              help="Refuse matches whose ground area differs from the pose's footprint by more than this factor.")
@click.option("--scale-margin", type=click.FloatRange(1.0, 16), default=1.0, show_default=True,
              help="A photo finer on the ground than a tile is shrunk until its pixels are at most this many times "
                   "finer than the tile's (full-size photos against coarser tiles; docs/localization.md).")
@click.option("--queries-from", default="test", show_default=True,
              help="Localize the queries of this split (test, train); 'all': every query of the dataset.")
@click.option("--queries", type=click.Choice(["all", "with-positive"]), default="all", show_default=True,
              help="all: every query of the split, a positive in the gallery or not (its error is measured all the "
                   "same); with-positive: only those eval scores.")
@click.option("--gallery", type=click.Choice(["all", "test-area"]), default="all", show_default=True)
@click.option("--gallery-zooms", callback=zooms_callback, default=None, help="Only tiles of these levels.")
@click.option("--query-location", type=click.Choice(["footprint", "camera"]), default="footprint", show_default=True,
              help="Estimate the footprint centre (as eval measures it) or the point under the camera.")
@workers_option("threads matching queries", "; with a learned matcher one, whose torch threads use\nevery core")
@click.option("--batch-size", type=click.IntRange(1, 4096), default=EMBED_BATCH, show_default=True,
              help="Images per batch when embedding.")
@click.option("--device", default=None, callback=device_callback,
              help="torch device for embedding and the learned matchers (default: cuda when available).")
@precision_option
@click.option("--dem", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="A DEM/DSM GeoTIFF (any CRS): lift each match's tile pixels onto it and solve the camera's 3D pose "
                   "(OpenCV solvePnPRansac) instead of a flat-ground homography (docs/localization.md).")
@dask_options
@overwrite_option
def localize(dataset, checkpoint, embeddings, backbone, pretrained, hub, weights, img_size, seed, out, top_k, matcher, ground_warp,
             second_pass, transform,
             min_inliers, ratio, reproj_px, scale_tolerance, scale_margin, queries_from, queries, gallery, gallery_zooms,
             query_location, workers, batch_size, device, precision, dem, dask, dask_scheduler_file, dask_dashboard,
             overwrite):
    """Refine each query's retrieval to a position in metres by matching it against its top-K tiles."""
    from ..evaluate.run import EvalOptions
    from ..log import get_logger
    from ..matching.match import MatchOptions
    from ..matching.run import LocalizeOptions
    from ..matching.run import localize as run
    from ..tables.reports import REPORT_MD

    model = model_from_options(backbone, pretrained, hub, weights, img_size, seed)
    opts = LocalizeOptions(
        top_k=top_k, workers=workers, dem=dem,
        ranking=EvalOptions(split=queries_from, queries=queries, gallery=gallery, gallery_zooms=gallery_zooms,
                            query_location=query_location, batch_size=batch_size, device=device, precision=precision),
        match=MatchOptions(matcher=matcher, transform=transform, ratio=ratio, min_inliers=min_inliers,
                           reproj_px=reproj_px, scale_tolerance=scale_tolerance, scale_margin=scale_margin,
                           ground_warp=ground_warp, second_pass=second_pass, device=device),
    )
    with cluster_from(dask, dask_scheduler_file, dask_dashboard) as executor:  # embedding and matching there
        r = run(dataset, out, opts, embeddings=embeddings, checkpoint=checkpoint, model=model, overwrite=overwrite,
                executor=executor)
    f, t1 = r["refined"], r["top1_positive"]["refined"]
    get_logger("localize").info(
        f"{r['localized']} of {r['queries']} queries localized; median error {f['median_m']:.1f} m, "
        f"within 10 m {100 * f['within_10m']:.1f}%; Dis@1 {r['dis@1_m']['refined']:.1f} m refined vs "
        f"{r['dis@1_m']['retrieval']:.1f} m retrieval only"
        + (f"; top-1 positive: median {t1['median_m']:.1f} m" if t1.get("queries") else "")
    )
    click.echo(str(Path(out) / REPORT_MD))
