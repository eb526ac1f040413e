"""`gtauav import`: other datasets in (GTA-UAV's meta files, UAV-VisLoc)."""

from __future__ import annotations

from pathlib import Path

import click

from ..cores import default_workers
from .options import overwrite_option, parse_name_list, renamed, threshold_options, workers_option, zooms_callback


@click.group("import")
def import_() -> None:
    """Bring another dataset's files into our tables."""


@import_.command("game4loc", epilog="""\b
Example:
  gtauav import game4loc /data/GTA-UAV-LR DATASET --split cross-area
  gtauav train DATASET --out RUN && gtauav eval DATASET --checkpoint RUN/best.pt --out report/
""")
@click.argument("root", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.argument("dataset", type=click.Path(file_okay=False, path_type=Path))
@click.option("--split", "kind", type=click.Choice(["same-area", "cross-area"]), default="same-area", show_default=True,
              help="Which pair of meta files to import.")
@click.option("--map-px", type=int, default=24576, show_default=True, help="Side of the GTA-UAV map in pixels.")
@click.option("--map-gsd", type=float, default=0.45, show_default=True, help="Location units per map pixel.")
@overwrite_option
def import_game4loc(root, dataset, kind, map_px, map_gsd, overwrite):
    """The official GTA-UAV layout (drone/images, satellite/, *-drone2sate-*.json) as a DATASET."""
    from ..dataset import Dataset
    from ..interop.game4loc_import import import_game4loc as run
    from ..log import log_summary

    log_summary("import", run(root, dataset, kind=kind, map_px=map_px, map_gsd=map_gsd, overwrite=overwrite))
    click.echo(str(Dataset(dataset).table_path("pairs")))


@import_.command("visloc", epilog="""\b
Examples:
  gtauav import visloc /data/UAV-VisLoc DATASET
  gtauav import visloc /data/UAV-VisLoc DATASET --split cross-area --test-maps 03,08 --hfov 70
  gtauav import visloc /data/UAV-VisLoc DATASET --flights 01,02,03 --zooms 3-5 --yaw-column Phi2
""")
@renamed("--test-flights", "--test-maps")
@click.argument("root", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.argument("dataset", type=click.Path(file_okay=False, path_type=Path))
@click.option("--flights", default=None, metavar="NN,NN", help="Import only these flight folders (default: all).")
@click.option("--zooms", callback=zooms_callback, default=None,
              help="Levels to tile per map (default: per map, the level whose tiles match the median footprint, "
                   "and its two neighbours).")
@click.option("--tile-size", type=int, default=256, show_default=True)
@click.option("--format", "fmt", type=click.Choice(["png", "jpg", "webp"]), default="jpg", show_default=True)
@click.option("--hfov", type=float, default=None,
              help="Horizontal field of view (degrees) for photos whose EXIF has no focal length.")
@click.option("--yaw-column", type=click.Choice(["Phi1", "Phi2", "Kappa", "none"]), default="Phi1", show_default=True,
              help="The CSV column read as the heading (degrees clockwise from north); see docs/interop.md.")
@click.option("--ground-elevation", type=float, default=0.0, show_default=True,
              help="Subtracted from the CSV's height to give the height above the ground (m).")
@click.option("--split", type=click.Choice(["same-area", "cross-area"]), default="same-area", show_default=True,
              help="cross-area splits by flight: the test flights' photos are test.")
@click.option("--test-maps", default=None, metavar="NN,NN",
              help="cross-area: the test flights, each a map of the dataset, as `gtauav pair --test-maps` names "
                   "them (default: --test-fraction of them, chosen by --seed).")
@click.option("--test-fraction", type=float, default=0.2, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@threshold_options
@click.option("--dem", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="A DEM (GeoTIFF or VRT, any CRS) covering every flight's map: the CSV's heights are read as above "
                   "its datum (sea level) and footprints lie on it (docs/terrain.md); not with --ground-elevation.")
@workers_option("threads tiling and encoding")
@overwrite_option
def import_visloc(root, dataset, flights, zooms, tile_size, fmt, hfov, yaw_column, ground_elevation, split,
                  test_maps, test_fraction, seed, pos, semi, dem, workers, overwrite):
    """UAV-VisLoc (NN/NN.csv, NN/satelliteNN.tif, NN/drone/) as a DATASET with one map per flight.

    Tiles each map (warped to its UTM zone), writes DATASET/visloc_poses.csv,
    links the photos and pairs them; `gtauav train` and `gtauav eval` then run on it.
    """
    from ..dataset import Dataset
    from ..interop.visloc import VisLocOptions
    from ..interop.visloc import import_visloc as run
    from ..log import log_summary

    opts = VisLocOptions(zooms=zooms, tile_size=tile_size, fmt=fmt, hfov=hfov, yaw_column=yaw_column,
                         ground_elevation=ground_elevation, flights=parse_name_list(flights), split=split,
                         test_flights=parse_name_list(test_maps), test_fraction=test_fraction, seed=seed, pos=pos,
                         semi=semi, workers=workers or default_workers(), dem=dem)
    log_summary("import", run(root, dataset, opts, overwrite=overwrite))
    click.echo(str(Dataset(dataset).table_path("pairs")))
