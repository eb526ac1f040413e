"""`gtauav import` (other datasets in) and `gtauav poses from-images` (DJI photos)."""

from __future__ import annotations

from pathlib import Path

import click

from .options import handle_errors, overwrite_option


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
@handle_errors
def import_game4loc(root, dataset, kind, map_px, map_gsd, overwrite):
    """The official GTA-UAV layout (drone/images, satellite/, *-drone2sate-*.json) as a DATASET."""
    from ..interop.game4loc_import import import_game4loc as run

    r = run(root, dataset, kind=kind, map_px=map_px, map_gsd=map_gsd, overwrite=overwrite)
    click.echo(f"{dataset}: {r['tiles']} tiles, {r['queries']} queries, {r['pairs']} pairs")


@click.group()
def poses() -> None:
    """Pose files from other sources."""


@poses.command("from-images", epilog="""\b
Example:
  gtauav poses from-images flight/ --out poses.csv --ground-elevation 12.5
""")
@click.argument("folder", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--ground-elevation", type=float, default=0.0, show_default=True,
              help="Ground height relative to the take-off point (m): alt = RelativeAltitude - this.")
@click.option("--hfov", type=float, default=None, help="Fallback when EXIF has no focal length.")
@click.option("--vfov", type=float, default=None)
@overwrite_option
@handle_errors
def from_images(folder, out, ground_elevation, hfov, vfov, overwrite):
    """Poses from DJI photos' XMP (GPS, RelativeAltitude, gimbal angles) and EXIF (camera)."""
    import pyarrow as pa
    from pyarrow import csv

    from ..errors import DatasetError
    from ..interop.dji import poses_from_images
    from ..log import get_logger
    from ..tables.atomic import atomic_path

    if out.exists() and not overwrite:
        raise DatasetError(f"{out} exists; pass --overwrite")
    cols = poses_from_images(folder, ground_elevation, hfov, vfov)
    with atomic_path(out) as tmp:
        csv.write_csv(pa.table(cols), tmp)
    if ground_elevation == 0:
        get_logger("poses").warning("alt is DJI's RelativeAltitude: height above the take-off point, not above the "
                                    "ground under the drone; give --ground-elevation where the terrain is not flat")
    click.echo(str(out))
