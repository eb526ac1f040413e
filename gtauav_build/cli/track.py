"""`gtauav track`: every frame of a drone video given a position on a gtauav index."""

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
    renamed,
    top_k_option,
)

TRACK_EXAMPLES = """\b
Examples:
  gtauav track INDEX DJI_0042.MP4 --out track/                      # its DJI_0042.SRT beside it
  gtauav track INDEX flight.mp4 --out track/ --fps 10 --key-every 2 --start 40.6485,15.0030
  gtauav track INDEX frames/ --poses frames.csv --fps 2 --out track/     # frames of `poses from-video`
  gtauav show track track/ --out track.png
\b
A position for every processed frame (track.csv / track.parquet / track.gpx / track.geojson):
keyframes placed on the map as `locate` places a photo, the frames between them carried by
optical flow, each stretch between two fixes re-solved at the end, and every frame given a 90%
radius, uncertainty_m (docs/video.md). The telemetry's heights, gimbal angles and focal length
are read; its positions never are.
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
              help="Metres of estimated flow drift (the track's 90% radius less a fix's own) past which keyframes "
                   "come four times as often.")
@top_k_option("keyframe (near the footprint the track predicts)", "--keyframe-top-k", 6)
@click.option("--start", callback=lat_lon_callback, default=None, help="LAT,LON of the first frame, when known.")
@click.option("--near", callback=lat_lon_callback, default=None, help="LAT,LON: the flight is within --radius of it.")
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
    from ..locate.track import TrackOptions
    from ..locate.track import track as run
    from ..log import get_logger
    from ..matching.match import MatchOptions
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
