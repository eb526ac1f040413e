"""`gtauav tile`: cut a georeferenced mosaic into a tile pyramid."""

from __future__ import annotations

from pathlib import Path

import click

from ..cores import default_workers
from .options import cluster_from, dask_options, overwrite_option, pos_option, workers_option, zooms_callback

EXAMPLES = """\b
Examples:
  gtauav tile mosaic.tif DATASET --zooms 4-7
  gtauav tile map.png DATASET --bounds 0 0 11059 11059 --zooms 4-7 --offset 0 --offset 128
  gtauav tile ortho.tif DATASET --zooms 2,3,4 --format jpg --min-valid 0.5
  gtauav tile lonlat.tif DATASET --zooms 3-5 --warp          # degrees: warped to UTM while tiling
  gtauav tile ortho.tif DATASET --zooms auto --poses poses.csv   # levels from the footprints the poses imply
  gtauav tile big.tif DATASET --zooms 8-14 --dask local:2        # in stripes on Dask (docs/scale-out.md)
\b
--zooms auto picks the levels at which the poses' footprints get positives (IoU > --pos) and,
without --offset, cuts four grids (offsets 0, T/4, T/2, 3T/4): docs/tiling.md says why.
"""


@click.command(epilog=EXAMPLES)
@click.argument("mosaic", type=click.Path(path_type=Path))
@click.argument("dataset", type=click.Path(file_okay=False, path_type=Path))
@click.option("--zooms", callback=lambda c, p, v: v if v == "auto" else zooms_callback(c, p, v), default="4-7",
              show_default=True, help="Levels to cut: a range 4-7 or a list 2,3,5 (level z splits the longer side into "
                                      "2^z tiles), or auto with --poses.")
@click.option("--poses", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="A pose file: with --zooms auto the levels come from its footprints; with explicit --zooms, how "
                   "many poses get a positive is checked and a better choice named.")
@pos_option("With --poses: the IoU a positive needs (as `gtauav pair --pos`).")
@click.option("--tile-size", type=int, default=256, show_default=True, help="Tile side in pixels.")
@click.option("--offset", "offsets", type=int, multiple=True,
              help="Shift the grid by PX level pixels east and south (repeatable; default 0).")
@click.option("--format", "fmt", type=click.Choice(["png", "jpg", "webp"]), default="png", show_default=True)
@click.option("--min-valid", type=float, default=0.0, show_default=True,
              help="Skip tiles whose valid-pixel fraction is below this (tiles with none are never written).")
@click.option("--bounds", type=float, nargs=4, default=None, metavar="MINX MINY MAXX MAXY",
              help="Ground bounds (metres) for a plain image without georeferencing.")
@click.option("--crs", default=None, help="CRS of --bounds (EPSG:32633, WKT...). Omit for a local metric frame.")
@click.option("--warp", is_flag=True,
              help="A mosaic in degrees: warp it (bilinear, window by window) to --crs, default the UTM zone "
                   "of its centre.")
@click.option("--force", is_flag=True,
              help="Cut zooms more than 4 levels past the mosaic's resolution, or over 2 million tiles, or a "
                   "mosaic whose header declares over 1000 times more pixel bytes than the file holds.")
@workers_option("threads encoding tiles")
@dask_options
@overwrite_option
def tile(mosaic, dataset, zooms, poses, pos, tile_size, offsets, fmt, min_valid, bounds, crs, warp, force, workers,
         dask, dask_scheduler_file, dask_dashboard, overwrite):
    """Cut MOSAIC (GeoTIFF, or PNG/JPEG with --bounds) into DATASET/satellite/ and tiles.parquet.

    Tiles are named {zoom}_{offset}_{x}_{y}.{ext} (x column from west, y row from
    north). Rerunning with the same arguments resumes an interrupted run and does
    nothing after a finished one.
    """
    from ..log import get_logger, log_summary
    from ..tables.format import TABLES
    from ..tiles.pyramid import TileOptions, tile_mosaic

    log = get_logger("tile")
    auto = zooms == "auto"
    if auto and poses is None:
        raise click.UsageError("--zooms auto needs --poses FILE (the levels come from the poses' footprints)")
    if auto and not offsets:
        from ..pairing.zoom_choice import recommended_offsets

        offsets = recommended_offsets(tile_size)
    options = TileOptions(zooms=[0] if auto else zooms, tile_size=tile_size, offsets=list(offsets) or [0], fmt=fmt,
                          min_valid=min_valid, workers=workers or default_workers(), force=force)
    choose = None
    if poses is not None:
        from ..pairing.zoom_choice import advise_zooms

        def choose(grid, crs_wkt):
            return advise_zooms(poses, grid, crs_wkt, options.offsets, pos, None if auto else zooms, log)

    from ..cluster.executor import SERIAL

    with cluster_from(dask, dask_scheduler_file, dask_dashboard, here=SERIAL) as executor:  # stripes there: the same bytes
        summary = tile_mosaic(dataset, mosaic, options, bounds=bounds, crs=crs, warp=warp, overwrite=overwrite,
                              choose_zooms=choose, executor=executor)
    log_summary("tile", summary)
    click.echo(str(Path(dataset) / TABLES["tiles"].file))
