"""`gtauav synth` (procedural mosaics and poses) and `gtauav render` (drone views)."""

from __future__ import annotations

from pathlib import Path

import click

from .options import overwrite_option, renamed, size_callback, workers_option


@click.group()
def synth() -> None:
    """Synthetic inputs: a procedural orthomosaic, drone poses."""


@synth.command("map", epilog="""\b
Example:
  gtauav synth map world.tif --size 8192 --gsd 0.5 --seed 0
  gtauav synth map world.tif --size 2048 --dem-out world-dem.tif --relief 120
  gtauav synth map world.tif --size 2048 --world 2 --dsm-out world-dsm.tif --dem-out world-dem.tif   # in 3D
  gtauav synth map winter.tif --size 2048 --world 2 --season winter   # the same world in winter (leaf-off)
""")
@renamed("--dem", "--dem-out", type=click.Path(dir_okay=False, path_type=Path))
@renamed("--dsm", "--dsm-out", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("out", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--size", type=click.IntRange(64, 200_000), default=8192, show_default=True, help="Side in pixels.")
@click.option("--gsd", type=click.FloatRange(min=0.01), default=0.5, show_default=True, help="Metres per pixel.")
@click.option("--seed", type=int, default=0, show_default=True, help="Different seeds give different worlds.")
@click.option("--crs", default="EPSG:32633", show_default=True, help="CRS of the GeoTIFF ('none' for a local frame).")
@click.option("--origin", type=float, nargs=2, default=(500000.0, 4500000.0), show_default=True,
              metavar="X Y", help="North-west corner, metres.")
@click.option("--dem-out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the world's terrain here: seeded hills as a float32 GeoTIFF (docs/terrain.md).")
@click.option("--relief", type=click.FloatRange(0, 5000), default=120.0, show_default=True,
              help="--dem-out: metres from the terrain's lowest possible point to its highest.")
@click.option("--world", "generation", type=click.Choice(["1", "2"]), default="1", show_default=True,
              help="1: the flat first world (square blocks on a grid of roads); 2: hills, a river, irregular fields, "
                   "curving roads, villages of buildings and trees in 3D (docs/synthetic.md).")
@click.option("--dsm-out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="--world 2: also write its surface (terrain, roofs, tree crowns) here, on the mosaic's grid.")
@click.option("--season", type=click.Choice(["summer", "autumn", "winter", "snow", "spring"]), default="summer",
              show_default=True, help="--world 2: the land cover as this season draws it (the satellite side of a "
                                      "cross-season benchmark); the DSM and DEM are the same in every season.")
@overwrite_option
def synth_map(out, size, gsd, seed, crs, origin, dem_out, relief, generation, dsm_out, season, overwrite):
    """A georeferenced procedural orthomosaic (roads, blocks, fields, forest, water)."""
    from ..errors import UsageError
    from ..synth.mosaic import write_mosaic
    from ..synth.relief import write_dem

    crs = None if crs.lower() == "none" else crs
    if generation == "2":
        from ..synth.world_files import write_world

        for path in write_world(out, size=size, gsd=gsd, seed=seed, crs=crs, origin=tuple(origin), relief_m=relief,
                                dsm=dsm_out, dem=dem_out, overwrite=overwrite, season=season):
            click.echo(str(path))
        return
    if dsm_out is not None:
        raise UsageError("--dsm-out needs --world 2 (the first world has no buildings or trees in 3D)")
    if season != "summer":
        raise UsageError("--season needs --world 2 (the first world has one season)")
    write_mosaic(out, size=size, gsd=gsd, seed=seed, crs=crs, origin=tuple(origin), overwrite=overwrite)
    click.echo(str(out))
    if dem_out is not None:
        write_dem(dem_out, size * gsd, size * gsd, tuple(origin), crs, seed=seed, res=max(gsd * 4, 1.0), relief_m=relief,
                  overwrite=overwrite)
        click.echo(str(dem_out))


@synth.command("ortho", epilog="""\b
Example:
  gtauav synth map world.tif --size 2048 --dem-out world-dem.tif
  gtauav synth ortho world.tif world-sat.tif --dem world-dem.tif --sun 200,55
  gtauav tile world-sat.tif DATASET            # the satellite side, lit by another sun than the drone views
""")
@click.argument("mosaic", type=click.Path(dir_okay=False, exists=True, path_type=Path))
@click.argument("out", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--dem", type=click.Path(dir_okay=False, exists=True, path_type=Path), required=True,
              help="The mosaic's terrain (any CRS, covering it).")
@click.option("--sun", required=True, metavar="AZ,EL|random",
              help="The sun: azimuth (degrees clockwise from north) and elevation above the horizon, or 'random' "
                   "(drawn from --seed).")
@click.option("--seed", type=int, default=0, show_default=True, help="--sun random: which sun.")
@overwrite_option
def synth_ortho(mosaic, out, dem, sun, seed, overwrite):
    """A true orthophoto of MOSAIC under another sun: every pixel shaded and shadowed on the DEM."""
    from ..errors import UsageError
    from ..synth.ortho import write_true_ortho
    from ..synth.sunlight import parse_sun, view_sun

    spec = parse_sun(sun)
    if spec is None:
        raise UsageError("--sun none: give AZ,EL or random (an ortho without sunlight is MOSAIC itself)")
    write_true_ortho(mosaic, dem, out, view_sun(spec, seed, 0), overwrite=overwrite)
    click.echo(str(out))


@synth.command("poses", epilog="""\b
Example:
  gtauav synth poses --mosaic world.tif --n 2000 --seed 0 --out poses.csv
""")
@click.option("--mosaic", type=click.Path(dir_okay=False, exists=True, path_type=Path), required=True)
@click.option("--n", type=click.IntRange(1), default=2000, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--alt", type=float, nargs=2, default=(80.0, 650.0), show_default=True, metavar="MIN MAX")
@click.option("--pitch", type=float, nargs=2, default=(-100.0, -80.0), show_default=True, metavar="MIN MAX")
@click.option("--roll", type=float, nargs=2, default=(-10.0, 10.0), show_default=True, metavar="MIN MAX")
@click.option("--yaw", type=float, nargs=2, default=(-180.0, 180.0), show_default=True, metavar="MIN MAX")
@click.option("--hfov", type=float, default=60.0, show_default=True)
@click.option("--vfov", type=float, default=46.8, show_default=True)
@click.option("--width", type=int, default=512, show_default=True)
@click.option("--height", type=int, default=384, show_default=True)
@click.option("--layout", type=click.Choice(["uniform", "lines"]), default="uniform", show_default=True,
              help="Uniform positions, or straight survey lines (one altitude and heading per line).")
@click.option("--overlap", type=float, default=0.6, show_default=True,
              help="lines: overlap of consecutive views along the line (share of the footprint length).")
@overwrite_option
def synth_poses(mosaic, n, seed, out, alt, pitch, roll, yaw, hfov, vfov, width, height, layout, overlap, overwrite):
    """Seeded poses whose whole footprint lies inside MOSAIC (uniform, or along flight lines)."""
    from ..synth.poses import PoseRanges, sample_flight_lines, sample_poses, write_poses
    from ..tables.atomic import refuse_existing
    from ..tiles.source import open_mosaic

    refuse_existing(out, overwrite)  # before sampling: say so at once
    with open_mosaic(mosaic) as m:
        bounds = m.bounds
    ranges = PoseRanges(alt=alt, pitch=pitch, roll=roll, yaw=yaw, hfov=hfov, vfov=vfov, width=width, height=height)
    if layout == "lines":
        poses = sample_flight_lines(bounds, n, seed=seed, ranges=ranges, overlap=overlap)
    else:
        poses = sample_poses(bounds, n, seed=seed, ranges=ranges)
    write_poses(out, poses, overwrite=overwrite)
    click.echo(str(out))


@synth.command("flight", epilog="""\b
Examples:
  gtauav synth flight --mosaic world.tif --out flight.mp4                     # 2 min, 30 fps, a figure of eight
  gtauav synth flight --mosaic world.tif --out survey.mp4 --path lines --tilt 0 --seconds 60
  gtauav synth flight --mosaic world.tif --out low.mp4 --dsm dsm.tif --dem dem.tif --sun 135,40 --alt 80 \\
      --size 320x240 --fps 10                                                 # in 3D: walls, lean, shadows
\b
Writes FLIGHT.mp4, FLIGHT.SRT (DJI Mavic 3 Enterprise telemetry, one subtitle a frame) and
FLIGHT.truth.csv (every frame's pose, unrounded); `gtauav poses from-video FLIGHT.mp4` reads them.
""")
@click.option("--mosaic", type=click.Path(dir_okay=False, exists=True, path_type=Path), required=True)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="The video (.mp4).")
@click.option("--seconds", type=click.FloatRange(0, 3600, min_open=True), default=120.0, show_default=True)
@click.option("--fps", type=click.FloatRange(0, 120, min_open=True), default=30.0, show_default=True)
@click.option("--size", callback=size_callback, default="640x360", show_default=True, help="WIDTHxHEIGHT of the frames.")
@click.option("--alt", type=click.FloatRange(1, 5000), default=120.0, show_default=True,
              help="Metres above the ground; with --dsm or --dem above the take-off point (the ground under the "
                   "first frame), held constant as a manual DJI flight holds it.")
@click.option("--speed", type=click.FloatRange(0, 50, min_open=True), default=8.0, show_default=True,
              help="Ground speed, m/s.")
@click.option("--tilt", type=click.FloatRange(0, 60), default=20.0, show_default=True,
              help="The gimbal's tilt from nadir towards the heading, degrees.")
@click.option("--hfov", type=click.FloatRange(1, 150), default=70.0, show_default=True)
@click.option("--path", "path_kind", type=click.Choice(["curve", "lines"]), default="curve", show_default=True,
              help="A figure of eight, or survey lines joined by turns.")
@click.option("--style", type=click.Choice(["none", "mild", "strong"]), default="mild", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--dsm", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="A DSM GeoTIFF (terrain with roofs and trees): each pixel's ray meets it, as `gtauav render "
                   "--dsm` draws a view; --dem, when given, measures the take-off height.")
@click.option("--dem", type=click.Path(dir_okay=False, exists=True, path_type=Path), default=None,
              help="A DEM GeoTIFF (bare ground): the take-off height; rays meet it where no --dsm is given.")
@click.option("--sun", default=None, metavar="AZ,EL|random|none",
              help="With --dsm or --dem: one sun for the whole flight, at azimuth AZ (degrees clockwise from north) "
                   "and elevation EL, shading slopes and casting shadows; 'random' (the default) draws it from --seed.")
@click.option("--area", type=float, nargs=4, default=None, metavar="MINX MINY MAXX MAXY",
              help="Fly the path inside this box (metres, the mosaic's CRS; kept a view's width inside the mosaic), "
                   "e.g. over a village. Default: the whole mosaic.")
@workers_option("threads rendering frames")
@overwrite_option
def synth_flight(mosaic, out, seconds, fps, size, alt, speed, tilt, hfov, path_kind, style, seed, dsm, dem, sun, area,
                 workers, overwrite):
    """A rendered drone video over MOSAIC with its DJI .SRT telemetry and its truth."""
    from ..synth.flight import FlightPlan
    from ..synth.flight import synth_flight as run

    plan = FlightPlan(seconds=seconds, fps=fps, size=size, alt=alt, speed=speed, tilt=tilt, hfov=hfov,
                      path=path_kind, style=style, seed=seed, dsm=dsm, dem=dem, sun=sun, workers=workers,
                      area=area)
    res = run(mosaic, out, plan, overwrite=overwrite)
    for key in ("video", "srt", "truth"):
        click.echo(str(res[key]))
