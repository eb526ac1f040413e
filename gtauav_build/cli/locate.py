"""`gtauav locate`: photos without GPS found on a gtauav index."""

from __future__ import annotations

from pathlib import Path

import click

from ..matching.registry import DEFAULT_MATCHER
from .options import (
    Finite,
    device_callback,
    lat_lon_callback,
    matcher_options,
    model_from_options,
    model_options,
    overwrite_option,
    precision_option,
    top_k_option,
)

LOCATE_EXAMPLES = """\b
Examples:
  gtauav locate INDEX photos/ --out fixes/
  gtauav locate INDEX DJI_0042.JPG --out fixes/ --near 46.52,6.63 --radius 2000
  gtauav locate INDEX flight/ --out fixes/ --sequence --altitude 120 --assume-nadir
  gtauav show locate fixes/ DJI_0042.JPG --out fix.png
\b
Every photo gets a row in fixes.csv / fixes.parquet (located or not, with the reason);
the exit code is 1 only when no photo was located.
"""


@click.command("locate", epilog=LOCATE_EXAMPLES)
@click.argument("index_dir", metavar="INDEX", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.argument("photos", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Folder for the fixes.")
@model_options
@top_k_option("photo")
@click.option("--near", callback=lat_lon_callback, default=None, help="LAT,LON: only tiles within --radius of it.")
@click.option("--radius", type=Finite(0, None, min_open=True), default=None,
              help="Metres around --near, or around the previous fix with --sequence (default 500 there).")
@click.option("--sequence", is_flag=True,
              help="The photos are one flight in capture order: search near the previous fix first.")
@click.option("--altitude", type=Finite(0, None, min_open=True), default=None,
              help="Height above the ground (m) for photos that record none.")
@click.option("--ground-elevation", type=Finite(), default=None,
              help="The ground's height in the photo's altitude reference (as `poses from-images`).")
@click.option("--assume-nadir", is_flag=True, help="Photos that record no attitude look straight down.")
@click.option("--hfov", type=Finite(1, 179), default=None, help="For photos that record no focal length.")
@click.option("--min-inliers", type=click.IntRange(4, None), default=None,
              help="Fewer inliers than this: the tile does not locate the photo (default: the matcher's own).")
@matcher_options(DEFAULT_MATCHER)
@click.option("--recursive", is_flag=True, help="Look for photos in subfolders too.")
@click.option("--device", default=None, callback=device_callback,
              help="torch device for embedding the photos and the learned matchers.")
@precision_option
@overwrite_option
def locate(index_dir, photos, out, checkpoint, backbone, pretrained, hub, weights, img_size, seed, top_k, near, radius,
           sequence, altitude, ground_elevation, assume_nadir, hfov, min_inliers, matcher, ground_warp, second_pass,
           recursive, device, precision, overwrite):
    """Find PHOTOS (files or folders) that have no position on the map of INDEX."""
    from ..locate.run import LocateOptions
    from ..locate.run import locate as run
    from ..log import get_logger
    from ..matching.match import MatchOptions
    from ..tables.reports import FIXES_CSV

    model = model_from_options(backbone, pretrained, hub, weights, img_size, seed)
    match = MatchOptions(matcher=matcher, min_inliers=min_inliers, ground_warp=ground_warp, second_pass=second_pass,
                         device=device)
    opts = LocateOptions(top_k=top_k, match=match, altitude=altitude,
                         ground_elevation=ground_elevation, assume_nadir=assume_nadir, hfov=hfov, near=near,
                         radius=radius, sequence=sequence, device=device, precision=precision)
    s = run(index_dir, list(photos), out, opts, model=model, checkpoint=checkpoint, overwrite=overwrite,
            recursive=recursive)
    inl = "-" if s["median_inliers"] is None else f"{s['median_inliers']:.0f}"
    get_logger("locate").info(f"located {s['located']} of {s['photos']} photos; median inliers {inl}; "
                              f"{s['seconds']['per_photo']:.2f} s per photo")
    click.echo(str(Path(out) / FIXES_CSV))
    if not s["located"]:
        first = next(iter(s["not_located"].values()), "no photo")
        raise click.ClickException(f"no photo located, e.g. {first}")
