"""The demo: a synthetic world through every stage, trained model against the untrained baseline.

world (procedural GeoTIFF) -> tile -> poses -> render (mild domain gap) -> pair
-> train (small timm backbone, weighted-InfoNCE, mutually exclusive batches)
-> eval of the trained checkpoint and of the same network untrained.
Every stage resumes: a rerun skips what is done (tiles, images, a finished run).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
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
    view: tuple[int, int]  # rendered drone image size
    img_size: int
    epochs: int
    batch_size: int


FULL = DemoConfig(size=4096, gsd=0.5, zooms=(3, 4, 5), poses=2000, alt=(80.0, 300.0), view=(256, 192),
                  img_size=128, epochs=5, batch_size=64)
QUICK = DemoConfig(size=2048, gsd=0.5, zooms=(2, 3, 4), poses=600, alt=(80.0, 200.0), view=(192, 144),
                   img_size=96, epochs=4, batch_size=32)
HEADLINE = ("recall@1", "recall@5", "ap", "sdm@3", "dis@1")


def run_demo(out: Path, quick: bool = False, seed: int = 0, overwrite: bool = False) -> dict:
    import torch

    from ..evaluate.run import EvalOptions, evaluate
    from ..learn.model import build_model, save_checkpoint
    from ..learn.train import TrainOptions, train
    from ..pairing.build import PairOptions, build_pairs
    from ..tiles.pyramid import TileOptions, build_pyramid
    from ..tiles.source import open_mosaic
    from .mosaic import write_mosaic
    from .poses import PoseRanges, sample_poses, write_poses_csv
    from .render_run import render_poses

    cfg = QUICK if quick else FULL
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mosaic_path = out / f"world-seed{seed}-{cfg.size}px.tif"
    if overwrite or not mosaic_path.exists():
        log.info(f"[1/6] generating a {cfg.size} x {cfg.size} px synthetic world (seed {seed})")
        write_mosaic(mosaic_path, size=cfg.size, gsd=cfg.gsd, seed=seed)
    dataset = out / "dataset"
    log.info("[2/6] tiling")
    with open_mosaic(mosaic_path) as src:
        tiles = build_pyramid(src, dataset, TileOptions(zooms=list(cfg.zooms), offsets=[0, 128]), overwrite=overwrite)
        bounds = src.bounds
    poses_path = out / "poses.csv"
    if overwrite or not poses_path.exists():
        ranges = PoseRanges(alt=cfg.alt, width=cfg.view[0], height=cfg.view[1])
        write_poses_csv(poses_path, sample_poses(bounds, cfg.poses, seed=seed, ranges=ranges))
    log.info("[3/6] rendering drone views")
    render_poses(dataset, mosaic_path, poses_path, style="mild", seed=seed, overwrite=overwrite)
    log.info("[4/6] pairing")
    build_pairs(dataset, poses_path, PairOptions(seed=seed), overwrite=True)
    counts = json.loads((dataset / "dataset.json").read_text())["pairing"]["counts"]

    run = out / "run"
    opts = TrainOptions(img_size=cfg.img_size, epochs=cfg.epochs, batch_size=cfg.batch_size, lr=2e-3,
                        temperature=0.1, seed=seed, eval_every=0)
    done = (run / "last.pt").exists() and not overwrite and \
        torch.load(run / "last.pt", map_location="cpu", weights_only=False).get("epoch") == cfg.epochs - 1
    if not done:
        log.info(f"[5/6] training {opts.backbone} for {cfg.epochs} epochs")
        train(dataset, run, opts, resume=(run / "last.pt").exists() and not overwrite, overwrite=overwrite)
    torch.manual_seed(seed)
    baseline = build_model(opts.backbone, opts.img_size, temperature=opts.temperature)
    save_checkpoint(run / "untrained.pt", baseline, {"epoch": None, "step": 0})
    log.info("[6/6] evaluating the trained model and the untrained baseline")
    results = {}
    for name, ckpt in (("trained", run / "last.pt"), ("baseline", run / "untrained.pt")):
        res = evaluate(dataset, out / f"report-{name}", EvalOptions(), checkpoint=ckpt, overwrite=True)
        results[name] = {k: res["metrics"][k] for k in ("queries", "gallery", *HEADLINE)}
    summary = {
        "trained": results["trained"],
        "baseline": results["baseline"],
        "dataset": {"path": str(dataset), "tiles": tiles.total, "queries": counts["queries"], "pairs": counts["pairs"],
                    "positive_pairs": counts["positive_pairs"], "semipositive_pairs": counts["semipositive_pairs"],
                    "queries_per_split": counts["queries_per_split"]},
        "reports": {k: str(out / f"report-{k}" / "report.md") for k in results},
        "config": asdict(cfg),
        "seed": seed,
    }
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    lines = [
        f"world {cfg.size} px at {cfg.gsd} m; {tiles.total} tiles; {counts['queries']} queries "
        f"({counts['queries_per_split']['test']} test); {counts['pairs']} pairs "
        f"({counts['positive_pairs']} positive, {counts['semipositive_pairs']} semi-positive)",
        "",
        f"{'model':<10} {'queries':>7} {'R@1':>7} {'R@5':>7} {'AP':>7} {'SDM@3':>7} {'Dis@1':>9}",
    ]
    for name, m in results.items():
        lines.append(f"{name:<10} {m['queries']:>7} {100 * m['recall@1']:>6.2f}% {100 * m['recall@5']:>6.2f}% "
                     f"{100 * m['ap']:>6.2f}% {100 * m['sdm@3']:>6.2f}% {m['dis@1']:>7.1f} m")
    lines += ["", f"reports: {summary['reports']['trained']}, {summary['reports']['baseline']}",
              f"numbers: {out / 'summary.json'}"]
    return {**summary, "lines": lines}
