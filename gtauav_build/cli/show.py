"""`gtauav show`: pictures of a built dataset."""

from __future__ import annotations

from pathlib import Path

import click

DS = click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))


@click.group()
def show() -> None:
    """Pictures of a dataset: the map with footprints, one query, statistics, one localization, one fix."""


@show.command("map", epilog="\b\nExample:\n  gtauav show map DATASET --out map.png")
@DS
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--max-side", type=click.IntRange(64, 20000), default=1600, show_default=True,
              help="Longest side of the picture, pixels (the tile level is chosen to fit).")
@click.option("--map", "map_name", default=None, help="The map to draw, in a dataset of several (e.g. UAV-VisLoc's 03).")
def show_map(dataset, out, max_side, map_name):
    """The mosaic with every footprint (blue train, orange test), the test area, a legend and a scale bar."""
    from ..viz.show import show_map as run

    click.echo(run(dataset, out, max_side, map_name)["out"])


@show.command("query", epilog="\b\nExample:\n  gtauav show query DATASET 000042 --out q.png")
@DS
@click.argument("query_id")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--localized", type=click.Path(file_okay=False, exists=True, path_type=Path), default=None,
              help="A `gtauav localize` report: say what heading the match gives and whether the pose's yaw disagrees.")
def show_query(dataset, query_id, out, localized):
    """The drone image beside the mosaic around its footprint (yellow), positive (green) and semi-positive (orange) tiles."""
    from ..viz.show import show_query as run

    click.echo(run(dataset, query_id, out, localized=localized)["out"])


@show.command("stats", epilog="\b\nExample:\n  gtauav show stats DATASET --out stats/")
@DS
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
def show_stats(dataset, out):
    """Histograms (altitude, angles, IoU, positives per query, pairs per zoom) as PNG, with the numbers."""
    from ..viz.show import show_stats as run

    click.echo(run(dataset, out)["out"])


@show.command("localization", epilog="\b\nExample:\n  gtauav show localization DATASET 000042 --localized loc/ --out q.png")
@DS
@click.argument("query_id")
@click.option("--localized", type=click.Path(file_okay=False, exists=True, path_type=Path), required=True,
              help="The report folder of `gtauav localize`.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
def show_localization(dataset, query_id, localized, out):
    """The drone view beside its chosen tile: inlier matches, the view's outline, true (green) and estimated (red) position."""
    from ..viz.localization import show_localization as run

    click.echo(run(dataset, query_id, localized, out)["out"])


@show.command("locate", epilog="\b\nExample:\n  gtauav show locate fixes/ DJI_0042.JPG --out fix.png")
@click.argument("fixes", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.argument("image")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
def show_locate(fixes, image, out):
    """A photo beside the map around its fix: the matched outline (yellow), its tile (green), the fix (red)."""
    from ..viz.locate import show_locate as run

    click.echo(run(fixes, image, out)["out"])


@show.command("track", epilog="\b\nExample:\n  gtauav show track track/ --out track.png")
@click.argument("track_dir", metavar="TRACK", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--truth", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="frame, x, y of the true path (default: VIDEO-STEM.truth.csv beside the video, when there).")
def show_track(track_dir, out, truth):
    """A track over its map: map fixes (red), optical flow (yellow), predictions (magenta), the truth (cyan)."""
    from ..viz.track import show_track as run

    res = run(track_dir, out, truth)
    click.echo(res["out"])

