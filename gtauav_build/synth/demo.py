"""The demo: build a synthetic world and run every stage that exists on it."""

from __future__ import annotations

import json
from pathlib import Path

from ..log import get_logger
from ..tables.atomic import write_text_atomic

log = get_logger("demo")


def run_demo(out: Path, quick: bool = False, seed: int = 0, overwrite: bool = False) -> dict:
    from ..tiles.pyramid import TileOptions, build_pyramid
    from ..tiles.source import open_mosaic
    from .mosaic import write_mosaic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    size = 2048 if quick else 4096
    mosaic_path = out / f"world-{seed}-{size}.tif"
    if overwrite or not mosaic_path.exists():
        log.info(f"generating a {size} x {size} px synthetic world (seed {seed}) -> {mosaic_path}")
        write_mosaic(mosaic_path, size=size, gsd=0.5, seed=seed)
    dataset = out / "dataset"
    zooms = [3, 4, 5] if quick else [3, 4, 5, 6]
    with open_mosaic(mosaic_path) as src:
        tiles = build_pyramid(src, dataset, TileOptions(zooms=zooms, offsets=[0, 128]), overwrite=overwrite)
    summary = {"mosaic": str(mosaic_path), "dataset": str(dataset), "tiles": tiles.total,
               "tiles_per_zoom": tiles.tiles_per_zoom}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    lines = [
        f"mosaic   {mosaic_path} ({size} x {size} px at 0.5 m)",
        f"tiles    {tiles.total} ({', '.join(f'z{z}: {c}' for z, c in tiles.tiles_per_zoom.items())})",
        f"dataset  {dataset}",
        "pairing, training and evaluation are not built yet: the demo stops after tiling.",
    ]
    return {**summary, "lines": lines}
