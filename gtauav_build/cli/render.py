"""`gtauav render`: drone views drawn from any orthomosaic, with the camera model pairing uses."""

from __future__ import annotations

from pathlib import Path

import click

from .options import dask_options, dem_options, executor_from, overwrite_option, size_callback, workers_option


@click.command(epilog="""\b
Examples:
  gtauav render DATASET --mosaic world.tif --poses poses.csv
  gtauav render DATASET --mosaic world.tif --poses poses.csv --size 256x192 --style mild --seed 1
  gtauav render DATASET --mosaic world.tif --poses poses.csv --dask tcp://head:8786   # on a Dask cluster
  gtauav render DATASET --mosaic world.tif --poses poses.csv --dem world-dem.tif --sun 135,40
  gtauav render DATASET --mosaic world.tif --poses poses.csv --dsm dsm.tif --dem dem.tif   # houses, trees in 3D
""")
@click.argument("dataset", type=click.Path(file_okay=False, path_type=Path))
@click.option("--mosaic", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--poses", "poses_path", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--size", callback=size_callback, default=None, help="Output WIDTHxHEIGHT (default: the poses' width, height).")
@click.option("--style", type=click.Choice(["none", "mild", "strong"]), default="none", show_default=True,
              help="Domain gap: exposure/colour shift, blur, noise, haze, shadows (seeded per image).")
@click.option("--seed", type=int, default=0, show_default=True)
@workers_option("threads rendering views")
@dask_options
@dem_options
@click.option("--dsm", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="A DSM GeoTIFF (terrain with roofs and trees): each pixel's ray meets it, so buildings and trees "
                   "lean and hide what stands behind them; --dem, when given, still measures the altitudes.")
@click.option("--sun", default=None, metavar="AZ,EL|random|none",
              help="With --dem or --dsm: light each view by a sun at azimuth AZ (degrees clockwise from north) and "
                   "elevation EL above the horizon, shading slopes and casting shadows; 'random' (the default with "
                   "--dem or --dsm) draws one per view from --seed and its row.")
@overwrite_option
def render(dataset, mosaic, poses_path, size, style, seed, workers, dask, dask_scheduler_file, dask_dashboard, dem,
           alt_ref, dsm, sun, overwrite):
    """Render drone views of MOSAIC for the poses into DATASET/drone/images/ (skips finished images)."""
    from ..log import log_summary
    from ..synth.render_run import RenderOptions, render_poses

    options = RenderOptions(size=size, style=style, seed=seed, workers=workers, dem=dem, dsm=dsm, alt_ref=alt_ref,
                            sun=sun)
    with executor_from(dask, dask_scheduler_file, dask_dashboard, workers) as executor:
        r = render_poses(dataset, mosaic, poses_path, options, overwrite=overwrite, executor=executor)
    log_summary("render", r)
    click.echo(str(r.out))
