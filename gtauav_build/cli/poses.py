"""`gtauav poses`: pose tables from photos (EXIF/XMP), DJI telemetry and video, and poses refined by a
localize report."""

from __future__ import annotations

from pathlib import Path

import click

from .options import overwrite_option


@click.group()
def poses() -> None:
    """Pose files from other sources."""


def _lat_lon(text: str | None, ground_elevation) -> tuple[float, float] | None:
    """--takeoff LAT,LON, checked."""
    if text is None:
        return None
    if ground_elevation is not None:
        raise click.UsageError("--takeoff and --ground-elevation: give one (with --takeoff a DEM gives the ground)")
    try:
        lat, lon = (float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{text!r}: give LAT,LON in degrees, e.g. 47.3769,8.5417", param_hint="--takeoff") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise click.BadParameter(f"{text!r}: latitude in [-90, 90], longitude in [-180, 180]", param_hint="--takeoff")
    return lat, lon


@poses.command("from-images", epilog="""\b
Examples:
  gtauav poses from-images flight/ --out poses.csv --ground-elevation 12.5
  gtauav poses from-images survey/ --out poses.csv --recursive --sensor-aspect 3:2   # 1-inch 3:2 sensor
  gtauav poses from-images flight/ --out poses.csv --dataset DATASET --assume-nadir   # photos become its drone images
  gtauav poses from-images flight/ --out poses.csv --takeoff 47.3769,8.5417   # then pair --dem: hills, valleys
\b
Photos that give no pose are listed with their reason in OUT's stem + .rejects.csv
and on stderr; the others are written. The exit code is 1 only when no photo gave a pose.
""")
@click.argument("folder", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--ground-elevation", type=float, default=None,
              help="The ground's height in the photo's altitude reference (m): relative to the take-off point for "
                   "DJI's RelativeAltitude (default 0), above sea level for EXIF GPSAltitude (required then).")
@click.option("--takeoff", default=None, metavar="LAT,LON",
              help="The take-off point: altitudes stay as measured, with alt_ref takeoff (DJI's RelativeAltitude) or "
                   "asl (EXIF GPSAltitude) and the point, so that `pair --dem` and `render --dem` place each photo "
                   "on the terrain (docs/terrain.md); not with --ground-elevation.")
@click.option("--hfov", type=float, default=None, help="Fallback when a photo has no focal length.")
@click.option("--vfov", type=float, default=None, help="With --hfov (default: from hfov and the aspect).")
@click.option("--sensor-aspect", default="4:3", show_default=True, callback=lambda c, p, v: _aspect(v),
              help="The camera's native sensor aspect, for 35 mm equivalents of cropped (e.g. 16:9) photos.")
@click.option("--recursive", is_flag=True, help="Look for photos in subfolders too.")
@click.option("--assume-nadir", is_flag=True,
              help="Photos that record no attitude look straight down (pitch -90, roll 0), with the yaw of the flight "
                   "track between consecutive GPS fixes (0 without one); attitude_source says which.")
@click.option("--dataset", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Also make the written photos DATASET's drone images (hard links where possible, else copies).")
@overwrite_option
def from_images(folder, out, ground_elevation, takeoff, hfov, vfov, sensor_aspect, recursive, assume_nadir, dataset,
                overwrite):
    """Poses from drone photos: EXIF or DJI XMP position, DJI gimbal attitude, camera from XMP/EXIF."""
    from ..interop.photos import write_poses_from_images
    from ..log import get_logger

    log = get_logger("poses")
    point = _lat_lon(takeoff, ground_elevation)
    res = write_poses_from_images(folder, out, overwrite=overwrite, dataset=dataset, ground_elevation=ground_elevation,
                                  hfov=hfov, vfov=vfov, sensor_aspect=sensor_aspect, recursive=recursive,
                                  assume_nadir=assume_nadir, takeoff=point)
    if res["relative_altitude"] and not ground_elevation:
        log.warning("alt is DJI's RelativeAltitude: height above the take-off point, not above the "
                    "ground under the drone; give --ground-elevation where the terrain is not flat")
    if res["assumed_nadir"]:
        log.warning(f"{res['assumed_nadir']} photo(s) without attitude taken as nadir (--assume-nadir); "
                    "`gtauav localize` reports the heading each match implies (heading_disagrees)")
    if res["linked"]:
        log.info(", ".join(f"{n} {k}" for k, n in res["linked"].items()) + f" into {dataset}/drone/images")
    refused = res["refused"]
    total = res["written"] + len(refused)
    for r in refused[:20]:
        log.warning(f"refused {r['reason']}")
    if len(refused) > 20:
        log.warning(f"... and {len(refused) - 20} more")
    if refused and not res["written"]:
        raise click.ClickException(f"all {total} photos refused, e.g. {refused[0]['reason']}; every reason in "
                                   f"{res['rejects']}; nothing written")
    if refused:
        log.warning(f"{len(refused)} of {total} photos refused (reasons in {res['rejects']}); "
                    f"{res['written']} poses written")
    click.echo(str(out))


@poses.command("from-srt", epilog="""\b
Example:
  gtauav poses from-srt DJI_0042.SRT --out telemetry.csv
\b
Every record of a DJI subtitle file (Mavic 3 / Mini 3 / Air 2S bracketed, Phantom 4 /
Mavic Mini comma, Mavic Pro HOME/GPS/BAROMETER lines; docs/video.md): time_s, lat, lon,
rel_alt, abs_alt, gimbal and airframe angles where given, focal_len, datetime, the subtitle
index, the format, and a note where a record's time goes back or its position jumps.
Records cut short go to OUT's stem + .rejects.csv; the exit code is 1 only when none is usable.
""")
@click.argument("srt", type=click.Path(dir_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="The telemetry CSV.")
@overwrite_option
def from_srt(srt, out, overwrite):
    """Telemetry from a DJI video's subtitle (.SRT) file, one row per record."""
    from ..interop.srt import read_srt, write_telemetry
    from ..log import get_logger

    log = get_logger("poses")
    tel = read_srt(srt)
    rejects = write_telemetry(tel, out, overwrite=overwrite)
    noted = sum(bool(r.get("note")) for r in tel.rows)
    formats = sorted({r["format"] for r in tel.rows if r.get("format")})
    log.info(f"{len(tel.rows)} records ({', '.join(formats) or 'unknown'} format), "
             f"{tel.rows[-1]['time_s'] - tel.rows[0]['time_s']:.1f} s" + (f"; {noted} with a note" if noted else ""))
    for index, why in tel.refused[:10]:
        log.warning(f"refused subtitle {index}: {why}")
    if rejects is not None:
        log.warning(f"{len(tel.refused)} record(s) refused; every reason in {rejects}")
    click.echo(str(out))


@poses.command("from-video", epilog="""\b
Examples:
  gtauav poses from-video DJI_0042.MP4 --out frames.csv                       # its DJI_0042.SRT, a frame a second
  gtauav poses from-video DJI_0042.MP4 --out frames.csv --every 0.5 --dataset DATASET
  gtauav poses from-video flight.mp4 --srt flight.SRT --frames 200 --hfov 71 --assume-nadir
\b
Frames are written as JPEGs (--images, default OUT's folder / VIDEO-STEM_frames), each with
the telemetry interpolated to its time (docs/video.md); `gtauav pair --poses OUT` reads the file.
""")
@click.argument("video", type=click.Path(dir_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="The pose CSV.")
@click.option("--srt", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="The telemetry (default: VIDEO's stem + .SRT beside it).")
@click.option("--every", type=click.FloatRange(0, None, min_open=True), default=None,
              help="Seconds between frames (default 1).")
@click.option("--frames", "count", type=click.IntRange(1, None), default=None, help="Frames spread evenly instead.")
@click.option("--hfov", type=click.FloatRange(1, 179), default=None,
              help="The video's horizontal field of view (a video mode crops the sensor; default: the SRT's "
                   "35 mm equivalent focal length).")
@click.option("--ground-elevation", type=float, default=0.0, show_default=True,
              help="The ground's height above the take-off point (m).")
@click.option("--assume-nadir", is_flag=True,
              help="Frames whose telemetry has no gimbal angles look straight down, with the track's heading.")
@click.option("--images", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for the frames (default: OUT's folder / VIDEO-STEM_frames).")
@click.option("--dataset", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Also make the frames DATASET's drone images (hard links where possible, else copies).")
@overwrite_option
def from_video(video, out, srt, every, count, hfov, ground_elevation, assume_nadir, images, dataset, overwrite):
    """Frames of a drone video with the pose its DJI telemetry gives at each frame's time."""
    from ..interop.video import poses_from_video
    from ..log import get_logger

    log = get_logger("poses")
    res = poses_from_video(video, out, srt=srt, every=every, count=count, hfov=hfov, ground_elevation=ground_elevation,
                           assume_nadir=assume_nadir, images=images, dataset=dataset, overwrite=overwrite)
    log.info(f"{res['written']} frames of {res['duration']:.1f} s at {res['fps']:g} fps, telemetry {res['srt']}; "
             f"frames in {res['frames_folder']}")
    for frame, why in res["refused"][:10]:
        log.warning(f"refused frame {frame}: {why}")
    if res["refused"]:
        log.warning(f"{len(res['refused'])} frame(s) refused; every reason in {res['rejects']}")
    click.echo(str(out))


@poses.command("refine", epilog="""\b
Example:
  gtauav localize DATASET --backbone tf_efficientnet_lite0 --pretrained --queries-from all --top-k 20 --out loc/
  gtauav poses refine DATASET --localized loc/ --out refined.csv
  gtauav pair DATASET --poses refined.csv --overwrite
""")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--localized", type=click.Path(file_okay=False, exists=True, path_type=Path), required=True,
              help="The report folder of `gtauav localize`.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="The pose CSV to write.")
@overwrite_option
def refine(dataset, localized, out, overwrite):
    """A pose file with each localized photo's matched camera position and heading (the rest as they were)."""
    from ..log import get_logger
    from ..matching.refine import refine_poses

    res = refine_poses(dataset, localized, out, overwrite=overwrite)
    get_logger("poses").info(f"{res['queries']} poses: position from the match for {res['position_from_match']}, "
                             f"yaw for {res['yaw_from_match']} ({res['heading_disagreed']} disagreed with the "
                             "metadata by more than 30 degrees)")
    click.echo(str(out))


def _aspect(text: str) -> float:
    a, sep, b = str(text).partition(":")
    try:
        value = float(a) / float(b) if sep else float(a)
    except (ValueError, ZeroDivisionError):
        raise click.BadParameter(f"{text!r}: give W:H, e.g. 4:3 or 3:2") from None
    if not value > 0:
        raise click.BadParameter(f"{text!r}: both sides must be positive")
    if not 1.0 <= max(value, 1 / value) <= 4.0:
        raise click.BadParameter(f"{text!r}: an aspect between 1:1 and 4:1")
    return max(value, 1 / value)
