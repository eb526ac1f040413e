"""`gtauav index` (a dataset's tiles embedded once) and `gtauav locate` (photos without GPS found on it)."""

from __future__ import annotations

from pathlib import Path

import click

from ..learn import EMBED_BATCH
from ..localize.registry import DEFAULT_MATCHER
from .options import (
    Finite,
    cluster_from,
    dask_options,
    device_callback,
    matcher_options,
    model_from_options,
    model_options,
    overwrite_option,
    precision_option,
    renamed,
    top_k_option,
)

INDEX_EXAMPLES = """\b
Examples:
  gtauav index DATASET --backbone tf_efficientnet_lite0 --pretrained --out INDEX
  gtauav index DATASET --checkpoint RUN/best.pt --out INDEX --search hnsw     # millions of tiles
"""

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


def _near(ctx, param, value):
    if value is None:
        return None
    try:
        lat, lon = (float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"{value!r}: give LAT,LON in degrees, e.g. 46.52,6.63") from None
    return lat, lon


@click.command("locate", epilog=LOCATE_EXAMPLES)
@click.argument("index_dir", metavar="INDEX", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.argument("photos", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Folder for the fixes.")
@model_options
@top_k_option("photo")
@click.option("--near", callback=_near, default=None, help="LAT,LON: only tiles within --radius of it.")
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
    from ..localize.match import MatchOptions
    from ..locate.run import LocateOptions
    from ..locate.run import locate as run
    from ..log import get_logger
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


TRACK_EXAMPLES = """\b
Examples:
  gtauav track INDEX DJI_0042.MP4 --out track/                      # its DJI_0042.SRT beside it
  gtauav track INDEX flight.mp4 --out track/ --fps 10 --key-every 2 --start 40.6485,15.0030
  gtauav track INDEX frames/ --poses frames.csv --fps 2 --out track/     # frames of `poses from-video`
  gtauav show track track/ --out track.png
\b
A position for every processed frame (track.csv / track.parquet / track.gpx / track.geojson):
keyframes placed on the map as `locate` places a photo, the frames between them carried by
optical flow, both fused by a Kalman filter (docs/video.md). The telemetry's heights, gimbal
angles and focal length are read; its positions never are.
"""


@click.command("track", epilog=TRACK_EXAMPLES)
@renamed("--top-k", "--keyframe-top-k", type=click.IntRange(1, None))
@click.argument("index_dir", metavar="INDEX", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.argument("video", metavar="VIDEO|FRAMES", type=click.Path(exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Folder for the track.")
@click.option("--poses", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="FRAMES: their pose file (`poses from-video`): heights, attitude, field of view, times; never "
                   "its positions.")
@click.option("--srt", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="The video's telemetry (default: its stem + .SRT beside it).")
@model_options
@click.option("--fps", type=Finite(0, 120, min_open=True), default=10.0, show_default=True,
              help="Frames processed per second of video.")
@click.option("--key-every", type=Finite(0, None, min_open=True), default=2.0, show_default=True,
              help="Seconds between map fixes.")
@click.option("--drift-bound", type=Finite(0, None, min_open=True), default=6.0, show_default=True,
              help="Metres of estimated flow drift after which the next frame is matched to the map.")
@top_k_option("keyframe (near the footprint the track predicts)", "--keyframe-top-k", 6)
@click.option("--start", callback=_near, default=None, help="LAT,LON of the first frame, when known.")
@click.option("--near", callback=_near, default=None, help="LAT,LON: the flight is within --radius of it.")
@click.option("--radius", type=Finite(0, None, min_open=True), default=None, help="Metres around --near.")
@click.option("--altitude", type=Finite(0, None, min_open=True), default=None,
              help="Height above the ground (m) where the telemetry gives none.")
@click.option("--assume-nadir", is_flag=True, help="Frames whose telemetry has no gimbal attitude look straight down.")
@click.option("--hfov", type=Finite(1, 179), default=None, help="The video's field of view (default: the SRT's).")
@matcher_options(DEFAULT_MATCHER)
@click.option("--device", default=None, callback=device_callback, help="torch device for the learned matchers.")
@overwrite_option
def track(index_dir, video, out, poses, srt, checkpoint, backbone, pretrained, hub, weights, img_size, seed, fps, key_every,
          drift_bound, keyframe_top_k, start, near, radius, altitude, assume_nadir, hfov, matcher, ground_warp,
          second_pass, device,
          overwrite):
    """A position for every frame of VIDEO (or of a folder of FRAMES) on the map of INDEX, without GPS."""
    from ..localize.match import MatchOptions
    from ..locate.track import TrackOptions
    from ..locate.track import track as run
    from ..log import get_logger
    from ..tables.reports import TRACK_CSV

    model = model_from_options(backbone, pretrained, hub, weights, img_size, seed)
    match = MatchOptions(matcher=matcher, ground_warp=ground_warp, second_pass=second_pass, device=device)
    opts = TrackOptions(fps=fps, key_every=key_every, drift_bound=drift_bound, top_k=keyframe_top_k, match=match,
                        hfov=hfov, altitude=altitude, assume_nadir=assume_nadir, start=start, near=near, radius=radius,
                        device=device)
    s = run(index_dir, video, out, opts, srt=srt, model=model, checkpoint=checkpoint, overwrite=overwrite, poses=poses)
    get_logger("track").info(f"{s['placed']} of {s['frames']} frames placed ({s['map_fixes']} map fixes, {s['flow']} by "
                             f"flow, {s['none']} predicted); {s['jumps']} jump(s); {s['frames_per_second']:.1f} frames/s")
    click.echo(str(Path(out) / TRACK_CSV))
    if not s["placed"]:
        raise click.ClickException("no frame placed: no keyframe matched the map")

