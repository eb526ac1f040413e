"""Build a benchmark from a georeferenced mosaic and a folder of drone photos, and score every photo.

The photos' positions come from their EXIF GPS (or DJI's XMP), their attitude
from the gimbal angles DJI writes (or, with --assume-nadir, straight down along
the flight track), their camera from the focal length. The photos become the
dataset's drone images (hard links, else copies); the mosaic is cut at the
levels the photos' footprints need (--zooms auto) into four overlapping grids;
every photo is paired with the tiles its footprint overlaps and, by default,
scored zero-shot with the packaged ImageNet EfficientNet-Lite0 (Recall@K, AP,
SDM@K, Dis@K over every photo that has a positive). The dataset is then ready
for `gtauav train`, `gtauav eval` and `gtauav localize --queries-from all`.

    python examples/benchmark_from_photos.py mosaic.tif photos/ DATASET
    python examples/benchmark_from_photos.py mosaic.tif photos/ DATASET --zooms 4,5,6 --split cross-area --no-score
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gtauav_build.errors import GtauavError, UsageError
from gtauav_build.interop.photos import write_poses_from_images
from gtauav_build.log import get_logger
from gtauav_build.pairing.build import PairOptions, build_pairs
from gtauav_build.pairing.zoom_choice import advise_zooms, recommended_offsets
from gtauav_build.tiles.pyramid import TileOptions, tile_mosaic


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mosaic", type=Path, help="GeoTIFF in a projected CRS (UTM, ...)")
    ap.add_argument("photos", type=Path, help="folder of JPEG/TIFF drone photos")
    ap.add_argument("dataset", type=Path, help="output dataset folder")
    ap.add_argument("--zooms", default="auto", help="tile levels, comma-separated, or auto (from the footprints)")
    ap.add_argument("--tile-size", type=int, default=256)
    ap.add_argument("--ground-elevation", type=float, default=None,
                    help="ground height relative to take-off (DJI) or above sea level (EXIF GPS only), metres")
    ap.add_argument("--assume-nadir", action="store_true", help="photos without gimbal angles look straight down")
    ap.add_argument("--split", default="all", choices=["all", "same-area", "cross-area"],
                    help="all: every photo a test query (score your own flight); or a train/test split")
    ap.add_argument("--no-score", action="store_true", help="build the dataset only")
    ap.add_argument("--img-size", type=int, default=128, help="the zero-shot model's input size")
    ap.add_argument("--overwrite", action="store_true", help="replace a dataset already at DATASET")
    a = ap.parse_args(argv)

    if (a.dataset / "dataset.json").exists() and not a.overwrite:
        raise UsageError(f"{a.dataset} already holds a dataset; pass --overwrite to replace it")
    poses = a.dataset / "poses.csv"
    read = write_poses_from_images(a.photos, poses, overwrite=True, dataset=a.dataset,
                                   ground_elevation=a.ground_elevation, assume_nadir=a.assume_nadir)
    print(f"photos with a pose: {read['written']}, refused: {len(read['refused'])} (reasons in {read['rejects'].name})")

    offsets = recommended_offsets(a.tile_size)  # four overlapping grids: more photos get a positive
    auto = a.zooms == "auto"
    zooms = None if auto else [int(z) for z in a.zooms.split(",")]
    tiles = tile_mosaic(a.dataset, a.mosaic, TileOptions(zooms=zooms or [0], tile_size=a.tile_size, offsets=offsets),
                        overwrite=a.overwrite, choose_zooms=lambda grid, crs: advise_zooms(
                            poses, grid, crs, offsets, 0.39, zooms, get_logger("example")))
    print(f"tiles: {tiles.total} (levels {', '.join(map(str, tiles.tiles_per_zoom))})")

    split = "same-area" if a.split == "all" else a.split
    summary = build_pairs(a.dataset, poses, PairOptions(split=split, test_fraction=1.0 if a.split == "all" else 0.2),
                          overwrite=True)
    print("\n".join(summary.lines()))
    if a.no_score:
        return
    from gtauav_build.evaluate.run import EvalOptions, evaluate
    from gtauav_build.learn.model import build_model

    report = a.dataset.parent / f"{a.dataset.name}-zero-shot"
    model = build_model("tf_efficientnet_lite0", a.img_size, pretrained=True)
    m = evaluate(a.dataset, report, EvalOptions(split="all" if a.split == "all" else "test"), model=model,
                 overwrite=True)["metrics"]
    print(f"zero-shot: {m['queries']} photos scored, {m['gallery']} tiles: R@1 {100 * m['recall@1']:.2f}%  "
          f"R@5 {100 * m['recall@5']:.2f}%  AP {100 * m['ap']:.2f}%  Dis@1 {m['dis@1']:.1f} m  ({report / 'report.md'})")


if __name__ == "__main__":
    try:
        main()
    except GtauavError as exc:  # bad input: the one-line message, not a traceback
        sys.exit(f"error: {exc}")
