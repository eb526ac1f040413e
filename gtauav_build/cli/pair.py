"""`gtauav pair`: footprints, IoU pairs at every zoom level, splits."""

from __future__ import annotations

from pathlib import Path

import click

from .options import dem_options, overwrite_option, parse_name_list, threshold_options, zooms_callback

EXAMPLES = """\b
Examples:
  gtauav pair DATASET --poses poses.csv
  gtauav pair DATASET --poses poses.parquet --pos 0.39 --semi 0.14 --split cross-area
  gtauav pair DATASET --poses flights.jsonl --hfov 60 --vfov 46.8 --width 512 --height 384
  gtauav pair DATASET --poses poses.csv --split cross-area --test-region test.geojson --overwrite
  gtauav pair VISLOC --poses VISLOC/visloc_poses.csv --split cross-area --test-maps 03,08
  gtauav pair DATASET --poses dji.csv --dem dem.tif --alt-ref takeoff   # footprints on the terrain
"""


@click.command(epilog=EXAMPLES)
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--poses", "poses_path", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="CSV, Parquet or JSON Lines with one row per drone image (docs/poses.md).")
@threshold_options
@click.option("--zooms", callback=zooms_callback, default=None, help="Pair only these levels (default: all tiled).")
@click.option("--split", type=click.Choice(["same-area", "cross-area"]), default="same-area", show_default=True)
@click.option("--test-fraction", type=float, default=0.2, show_default=True, help="same-area: share of test queries.")
@click.option("--test-region", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="cross-area: GeoJSON polygons of the test area (default: the far half along the longer axis).")
@click.option("--test-maps", default=None, metavar="NAME,NAME",
              help="cross-area on a multi-map dataset: the maps (flights) whose queries are test "
                   "(default: --test-fraction of the maps, chosen by --seed).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--hfov", type=float, default=None, help="Default horizontal field of view (degrees).")
@click.option("--vfov", type=float, default=None, help="Default vertical field of view (degrees).")
@click.option("--width", type=int, default=None, help="Default image width (pixels).")
@click.option("--height", type=int, default=None, help="Default image height (pixels).")
@click.option("--max-range", type=float, default=10000.0, show_default=True,
              help="Refuse a pose whose image corner lands farther than this from the camera (m).")
@click.option("--min-in-map", type=click.FloatRange(0, 1), default=0.5, show_default=True,
              help="Refuse a pose whose footprint has less than this share of its area on the mosaic.")
@click.option("--drop-flagged", is_flag=True,
              help="Leave out the views and tiles DATASET/flags.parquet flags (written by `gtauav validate`).")
@click.option("--strict", is_flag=True, help="Fail on any refused row instead of writing it to rejects.parquet.")
@dem_options
@overwrite_option
def pair(dataset, poses_path, pos, semi, zooms, split, test_fraction, test_region, test_maps, seed, hfov, vfov, width,
         height, max_range, min_in_map, drop_flagged, strict, dem, alt_ref, overwrite):
    """Pair each drone pose in --poses with the tiles of DATASET its footprint overlaps.

    Writes DATASET/queries.parquet, pairs.parquet and rejects.parquet.
    Positive: IoU > --pos; semi-positive: --semi < IoU <= --pos (strict, as in the paper).
    """
    from ..dataset import Dataset
    from ..log import log_summary
    from ..pairing.build import PairOptions, build_pairs
    from ..pairing.poses import CameraDefaults

    opts = PairOptions(pos=pos, semi=semi, zooms=zooms, split=split, test_fraction=test_fraction,
                       test_region=test_region, seed=seed,
                       test_maps=parse_name_list(test_maps),
                       max_range=max_range, min_in_map=min_in_map, strict=strict, drop_flagged=drop_flagged,
                       camera=CameraDefaults(hfov, vfov, width, height), dem=dem, alt_ref=alt_ref)
    summary = build_pairs(dataset, poses_path, opts, overwrite=overwrite)
    log_summary("pair", summary)
    click.echo(str(Dataset(dataset).table_path("pairs")))
