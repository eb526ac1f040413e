"""Build a benchmark from a georeferenced mosaic and a folder of drone photos.

The photos' positions come from their EXIF GPS (or DJI's XMP), their attitude
from the gimbal angles DJI writes, their camera from the focal length; the
mosaic is cut into a tile pyramid; every photo is paired with the tiles its
footprint overlaps. The dataset is then ready for `gtauav train`, `gtauav eval`
and `gtauav localize`.

    python examples/benchmark_from_photos.py mosaic.tif photos/ DATASET --zooms 4,5,6
    python examples/benchmark_from_photos.py mosaic.tif photos/ DATASET --ground-elevation 12 --split cross-area
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from pyarrow import csv

from gtauav_build.errors import GtauavError
from gtauav_build.interop.photos import write_poses_from_images
from gtauav_build.pairing.build import PairOptions, build_pairs
from gtauav_build.tiles.pyramid import TileOptions, build_pyramid
from gtauav_build.tiles.source import open_mosaic


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mosaic", type=Path, help="GeoTIFF in a projected CRS (UTM, ...)")
    ap.add_argument("photos", type=Path, help="folder of JPEG/TIFF drone photos")
    ap.add_argument("dataset", type=Path, help="output dataset folder")
    ap.add_argument("--zooms", default="4,5,6", help="tile levels, comma-separated")
    ap.add_argument("--tile-size", type=int, default=256)
    ap.add_argument("--ground-elevation", type=float, default=None,
                    help="ground height relative to take-off (DJI) or above sea level (EXIF GPS only), metres")
    ap.add_argument("--split", default="same-area", choices=["same-area", "cross-area"])
    a = ap.parse_args(argv)

    zooms = [int(z) for z in a.zooms.split(",")]
    with open_mosaic(a.mosaic) as mosaic:  # two grids, the second shifted by half a tile: overlapping tiles
        tiles = build_pyramid(mosaic, a.dataset, TileOptions(zooms=zooms, tile_size=a.tile_size,
                                                            offsets=[0, a.tile_size // 2]), overwrite=True)
    print(f"tiles: {tiles.total}")

    poses = a.dataset / "poses.csv"
    read = write_poses_from_images(a.photos, poses, overwrite=True, ground_elevation=a.ground_elevation)
    print(f"photos with a pose: {read['written']}, refused: {len(read['refused'])} (reasons in {read['rejects'].name})")

    # the photos become the dataset's drone images: linked, never copied
    images = a.dataset / "drone" / "images"
    for name in csv.read_csv(poses).column("image").to_pylist():
        link = images / name
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.exists():
            os.symlink((a.photos / name).resolve(), link)

    summary = build_pairs(a.dataset, poses, PairOptions(split=a.split), overwrite=True)
    print("\n".join(summary.lines()))


if __name__ == "__main__":
    try:
        main()
    except GtauavError as exc:  # bad input: the one-line message, not a traceback
        sys.exit(f"error: {exc}")
