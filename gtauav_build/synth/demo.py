"""The demo: build a synthetic world and run every stage that exists on it."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..log import get_logger
from ..tables.atomic import write_text_atomic

log = get_logger("demo")


@dataclass(frozen=True)
class DemoConfig:
    size: int  # mosaic side, pixels
    gsd: float  # metres per pixel
    zooms: tuple[int, ...]
    poses: int
    alt: tuple[float, float]


FULL = DemoConfig(size=4096, gsd=0.5, zooms=(3, 4, 5), poses=2000, alt=(80.0, 300.0))
QUICK = DemoConfig(size=2048, gsd=0.5, zooms=(2, 3, 4), poses=600, alt=(80.0, 200.0))


def run_demo(out: Path, quick: bool = False, seed: int = 0, overwrite: bool = False) -> dict:
    from ..pairing.build import PairOptions, build_pairs
    from ..tiles.pyramid import TileOptions, build_pyramid
    from ..tiles.source import open_mosaic
    from .mosaic import write_mosaic
    from .poses import PoseRanges, sample_poses, write_poses_csv

    cfg = QUICK if quick else FULL
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mosaic_path = out / f"world-seed{seed}-{cfg.size}px.tif"
    if overwrite or not mosaic_path.exists():
        log.info(f"generating a {cfg.size} x {cfg.size} px synthetic world (seed {seed}) -> {mosaic_path}")
        write_mosaic(mosaic_path, size=cfg.size, gsd=cfg.gsd, seed=seed)
    dataset = out / "dataset"
    with open_mosaic(mosaic_path) as src:
        tiles = build_pyramid(src, dataset, TileOptions(zooms=list(cfg.zooms), offsets=[0, 128]), overwrite=overwrite)
        bounds = src.bounds
    poses_path = out / "poses.csv"
    if overwrite or not poses_path.exists():
        write_poses_csv(poses_path, sample_poses(bounds, cfg.poses, seed=seed, ranges=PoseRanges(alt=cfg.alt)))
    pairing = build_pairs(dataset, poses_path, PairOptions(seed=seed), overwrite=True)
    counts = json.loads((dataset / "dataset.json").read_text())["pairing"]["counts"]
    summary = {
        "mosaic": str(mosaic_path),
        "dataset": str(dataset),
        "tiles": tiles.total,
        "queries": counts["queries"],
        "pairs": counts["pairs"],
        "positive_pairs": counts["positive_pairs"],
        "semipositive_pairs": counts["semipositive_pairs"],
        "queries_per_split": counts["queries_per_split"],
        "stages_missing": ["render", "train", "eval"],
    }
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    lines = [
        f"mosaic    {mosaic_path} ({cfg.size} x {cfg.size} px at {cfg.gsd} m)",
        f"tiles     {tiles.total} ({', '.join(f'z{z}: {c}' for z, c in tiles.tiles_per_zoom.items())})",
        f"queries   {counts['queries']} ({counts['queries_per_split']['train']} train, "
        f"{counts['queries_per_split']['test']} test)",
        f"pairs     {counts['pairs']} ({counts['positive_pairs']} positive, {counts['semipositive_pairs']} semi-positive)",
        f"dataset   {dataset}  (summary: {out / 'summary.json'})",
        "rendering, training and evaluation are not built yet: the demo stops after pairing.",
    ]
    return {**summary, "lines": lines, "pair_summary": pairing}
