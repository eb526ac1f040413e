"""The demo: a synthetic world through every stage, and what training adds, in three rows.

world (the second generation's: its view from above, DSM and DEM; `--world 1` the flat first one)
-> the satellite side: its true ortho under one sun, tiled -> poses -> drone views rendered in 3D on the DSM,
each under its own seeded sun (mild domain gap) -> pairs on the DEM
-> fine-tune an ImageNet EfficientNet-Lite0 (packaged weights, no network;
weighted-InfoNCE, mutually exclusive batches, stem and early stages frozen)
-> eval of three models with eval's own code: the same network with random
weights, the ImageNet network with no training (zero-shot), and the fine-tuned one
-> localization of the fine-tuned model's top tiles to metres (`gtauav localize`).
Every stage resumes: a rerun skips what is done (tiles, images, a finished run).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from ..dataset import Dataset
from ..errors import UsageError
from ..evaluate.run import EvalOptions, evaluate
from ..log import get_logger
from ..pairing.build import PairOptions, build_pairs
from ..synth.mosaic import write_mosaic
from ..synth.ortho import write_true_ortho
from ..synth.poses import PoseRanges, sample_poses, write_poses
from ..synth.sunlight import Sun
from ..tables.atomic import write_text_atomic
from ..tables.reports import LAST_PT, REPORT_MD, SUMMARY_JSON
from ..tiles.source import open_mosaic

log = get_logger("demo")


@dataclass(frozen=True)
class DemoConfig:
    """The demo's world, poses and training recipe (QUICK for --quick, FULL otherwise)."""
    size: int  # mosaic side, pixels
    gsd: float  # metres per pixel
    zooms: tuple[int, ...]
    poses: int
    alt: tuple[float, float]
    view: tuple[int, int]  # rendered drone image size
    img_size: int
    epochs: int
    batch_size: int
    lr: float
    freeze: int  # stem + this many stages frozen
    train_pairs: str
    world: int = 2  # the synthetic world's generation (synth/world.py; 1: synth/mosaic.py, flat)
    satellite_season: str = "summer"  # the season the satellite side is drawn in (synth/world.py's SEASONS)


# The CPU recipe of docs/training.md: at equal time, many short epochs on the positive pairs beat
# a few long ones on positives + semi-positives on R@1 and AP (not on SDM@3 / Dis@1; see there).
BACKBONE = "tf_efficientnet_lite0"
FULL = DemoConfig(size=4096, gsd=0.5, zooms=(3, 4, 5), poses=2000, alt=(80.0, 300.0), view=(256, 192),
                  img_size=96, epochs=20, batch_size=32, lr=1e-3, freeze=2, train_pairs="positive")
QUICK = DemoConfig(size=2048, gsd=0.5, zooms=(2, 3, 4), poses=600, alt=(80.0, 200.0), view=(192, 144),
                   img_size=96, epochs=20, batch_size=32, lr=1e-3, freeze=2, train_pairs="positive")
HEADLINE = ("recall@1", "recall@5", "ap", "sdm@3", "dis@1")
RELIEF = 60.0  # metres of hills in the second world
SATELLITE_SUN = (160.0, 50.0)  # azimuth, elevation: the satellite's capture (the drone views draw their own)
LOCALIZE_TOP_K = 20  # the README's figures: the tiles localize matches against each view (`demo --top-k`)
MODELS = {"random_init": "random init", "zero_shot": "zero-shot", "fine_tuned": "fine-tuned"}


def run_demo(out: Path, quick: bool = False, seed: int = 0, overwrite: bool = False, epochs: int | None = None,
             world: int = 2, top_k: int = LOCALIZE_TOP_K, satellite_season: str = "summer") -> dict:
    """The whole pipeline on a synthetic world in ``out``.

    Args:
        out: the demo's folder (world, dataset, run, reports); a rerun resumes what is there.
        quick: the smaller world (QUICK) instead of FULL.
        seed: world, poses, split and training seed.
        overwrite: redo every stage.
        epochs: shortens (or lengthens) the fine-tuning; None keeps the recipe's (the README's figures).
        world: 2, the second-generation world in 3D (the default), or 1, the flat first one.
        top_k: the fine-tuned model's tiles localize matches against each view.
        satellite_season: with world 2, the season of the satellite side (the views stay in summer).

    Returns:
        summary.json's content, plus ``lines``: the result table the CLI prints.

    Raises:
        UsageError: ``epochs`` below 1.
    """
    from ..matching.run import LocalizeOptions, localize

    cfg = QUICK if quick else FULL
    if epochs is not None:
        if epochs < 1:
            raise UsageError(f"--epochs {epochs}: must be at least 1")
        cfg = replace(cfg, epochs=epochs)
    if world not in (1, 2):
        raise UsageError(f"--world {world}: choose 1 or 2")
    if world == 1 and satellite_season != "summer":
        raise UsageError("--satellite-season needs --world 2 (the first world has one season)")
    cfg = replace(cfg, world=world, satellite_season=satellite_season)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not overwrite and _built_world(out) not in (None, (world, satellite_season)):
        log.info(f"{out} holds another demo ({_built_world(out)}); building world {world} ({satellite_season}) anew")
        overwrite = True
    dataset, tiles = _build_dataset(out, cfg, seed, overwrite)
    counts = Dataset(dataset).section("pairing")["counts"]
    run = out / "run"
    _fine_tune(dataset, run, cfg, seed, overwrite)
    log.info("[6/7] evaluating: random init, zero-shot, fine-tuned")
    results = _evaluate_models(dataset, out, run, cfg, seed)
    log.info(f"[7/7] localizing: the fine-tuned model's top {top_k} tiles matched against each view")
    # the queries eval scores (those with a positive), as the README's figures have always been; a homography
    # even on the second world: PnP on the DSM places the camera, but on views of 192 x 144 from nearly straight
    # down it puts the point under it farther off than the homography does (docs/localization.md)
    loc_opts = LocalizeOptions(top_k=top_k, ranking=EvalOptions(queries="with-positive"))
    loc = localize(dataset, out / "localization", loc_opts, checkpoint=run / LAST_PT, overwrite=True)
    summary = _summary(out, dataset, run, cfg, seed, tiles.total, counts, results, loc)
    write_text_atomic(out / SUMMARY_JSON, json.dumps(summary, indent=2) + "\n")
    return {**summary, "lines": _lines(out, cfg, summary)}


def _built_world(out: Path) -> tuple[int, str] | None:
    """The world generation and satellite season of the demo finished in ``out`` (None: none finished; world 1
    for a summary from before the second world, summer before seasons)."""
    try:
        config = json.loads((out / SUMMARY_JSON).read_text())["config"]
        return int(config.get("world", 1)), str(config.get("satellite_season", "summer"))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _surfaces(out: Path, cfg: DemoConfig, seed: int) -> tuple[Path, Path]:
    """The second world's DSM and DEM files."""
    return out / f"world-seed{seed}-{cfg.size}px-dsm.tif", out / f"world-seed{seed}-{cfg.size}px-dem.tif"


def _world(out: Path, cfg: DemoConfig, seed: int, overwrite: bool) -> tuple[Path, Path]:
    """Stage 1: the world's view from above (what views are rendered from) and the satellite side (what is
    tiled): one file on the first world; on the second, its true ortho under SATELLITE_SUN, beside the DSM
    and DEM."""
    from ..synth.world_files import write_world  # numba: only for the second world

    mosaic_path = out / f"world-seed{seed}-{cfg.size}px.tif"
    if cfg.world == 1:
        if overwrite or not mosaic_path.exists():
            log.info(f"[1/7] generating a {cfg.size} x {cfg.size} px synthetic world (seed {seed})")
            write_mosaic(mosaic_path, size=cfg.size, gsd=cfg.gsd, seed=seed, overwrite=True)
        return mosaic_path, mosaic_path
    dsm, dem = _surfaces(out, cfg, seed)
    season = cfg.satellite_season
    satellite = out / f"world-seed{seed}-{cfg.size}px-satellite{'' if season == 'summer' else '-' + season}.tif"
    if overwrite or not all(p.exists() for p in (mosaic_path, dsm, dem, satellite)):
        log.info(f"[1/7] generating a {cfg.size} x {cfg.size} px world in 3D (seed {seed}) and its true ortho"
                 + ("" if season == "summer" else f" in {season}"))
        write_world(mosaic_path, size=cfg.size, gsd=cfg.gsd, seed=seed, relief_m=RELIEF, dsm=dsm, dem=dem,
                    overwrite=True)
        seen_from_above = mosaic_path
        if season != "summer":  # the same world's land cover in another season, its surfaces the same
            seen_from_above = out / f"world-seed{seed}-{cfg.size}px-{season}.tif"
            write_world(seen_from_above, size=cfg.size, gsd=cfg.gsd, seed=seed, relief_m=RELIEF, overwrite=True,
                        season=season)
        write_true_ortho(seen_from_above, dsm, satellite, Sun(*SATELLITE_SUN), overwrite=True)
    return mosaic_path, satellite


def _build_dataset(out: Path, cfg: DemoConfig, seed: int, overwrite: bool):
    """Stages 1-4: world, tiles, poses, rendered views, pairs; returns the dataset and the tiling summary."""
    return build_views(out, out / "dataset", out / "poses.csv", cfg, seed, seed, overwrite)


def build_views(world_dir: Path, dataset: Path, poses_path: Path, cfg: DemoConfig, world_seed: int, draw_seed: int,
                overwrite: bool, test_fraction: float = 0.2):
    """The demo's world in ``world_dir`` (made unless there), its satellite side tiled into ``dataset``,
    ``cfg.poses`` poses drawn into ``poses_path``, their views rendered and paired (pipeline/holdout.py
    builds held-out queries over the demo's world with it).

    Args:
        world_dir: the folder of the world's files (the demo's --out).
        dataset: the dataset folder to build.
        poses_path: the pose file to write (kept when there, unless ``overwrite``).
        cfg: the DemoConfig (world, size, zooms, poses, camera).
        world_seed: the world's seed.
        draw_seed: the poses', the style's, the suns' and the split's seed.
        overwrite: make the world, the tiles, the poses and the views anew.
        test_fraction: the share of poses in the test split (1: every one).

    Returns:
        (dataset, the tiling summary).
    """
    from ..synth.render_run import RenderOptions, render_poses
    from ..tiles.pyramid import TileOptions, build_pyramid

    mosaic_path, satellite = _world(world_dir, cfg, world_seed, overwrite)
    dsm, dem = _surfaces(world_dir, cfg, world_seed) if cfg.world == 2 else (None, None)
    log.info("[2/7] tiling")
    with open_mosaic(satellite) as src:
        tiles = build_pyramid(src, dataset, TileOptions(zooms=list(cfg.zooms), offsets=[0, 128]), overwrite=overwrite)
        bounds = src.bounds
    if overwrite or not poses_path.exists():
        ranges = PoseRanges(alt=cfg.alt, width=cfg.view[0], height=cfg.view[1])
        write_poses(poses_path, sample_poses(bounds, cfg.poses, seed=draw_seed, ranges=ranges), overwrite=True)
    log.info("[3/7] rendering drone views" + (" in 3D, each under its own sun" if dsm else ""))
    render_poses(dataset, mosaic_path, poses_path, RenderOptions(style="mild", seed=draw_seed, dem=dem, dsm=dsm),
                 overwrite=overwrite)
    log.info("[4/7] pairing")
    build_pairs(dataset, poses_path, PairOptions(seed=draw_seed, dem=dem, test_fraction=test_fraction),
                overwrite=True)
    return dataset, tiles


def train_options(cfg: DemoConfig, seed: int, **changes):
    """The demo's fine-tuning recipe as TrainOptions (benchmarks/bench_precision.py trains it too); ``changes``
    replace fields (e.g. ``precision="bf16"``)."""
    from ..learn.train import TrainOptions

    opts = TrainOptions(backbone=BACKBONE, pretrained=True, freeze=cfg.freeze, img_size=cfg.img_size,
                        epochs=cfg.epochs, batch_size=cfg.batch_size, lr=cfg.lr, temperature=0.1, seed=seed,
                        train_pairs=cfg.train_pairs, eval_every=0)
    return replace(opts, **changes)


def _fine_tune(dataset: Path, run: Path, cfg: DemoConfig, seed: int, overwrite: bool) -> None:
    """Stage 5: fine-tune into ``run``, resuming a run of the same settings and keeping a finished one."""
    import torch

    from ..learn.train import train

    opts = train_options(cfg, seed)
    last = torch.load(run / LAST_PT, map_location="cpu", weights_only=True) if (run / LAST_PT).exists() else None
    same = last is not None and not overwrite and last["config"].get("train") == asdict(opts)
    if last is not None and not same and not overwrite:
        log.info(f"{run} was trained with other settings; training anew")
    if not (same and last["epoch"] == cfg.epochs - 1):
        log.info(f"[5/7] fine-tuning ImageNet {BACKBONE} for {cfg.epochs} epochs")
        train(dataset, run, opts, resume=same, overwrite=not same)


def _evaluate_models(dataset: Path, out: Path, run: Path, cfg: DemoConfig, seed: int) -> dict:
    """Stage 6: the headline metrics of random init, zero-shot and the fine-tuned run, by eval's own code."""
    import torch

    from ..learn.model import build_model

    results = {}
    for name in MODELS:
        model = None
        if name != "fine_tuned":
            torch.manual_seed(seed)
            model = build_model(BACKBONE, cfg.img_size, pretrained=name == "zero_shot")
        res = evaluate(dataset, out / f"report-{name}", EvalOptions(), overwrite=True, model=model,
                       checkpoint=run / LAST_PT if model is None else None)
        results[name] = {k: res["metrics"][k] for k in ("queries", "gallery", *HEADLINE)}
    return results


def _summary(out: Path, dataset: Path, run: Path, cfg: DemoConfig, seed: int, n_tiles: int, counts: dict,
             results: dict, loc: dict) -> dict:
    """summary.json's content."""
    from ..learn.train import read_history

    return {
        "models": results,
        "backbone": BACKBONE,
        "train_seconds": sum(h.get("seconds", 0.0) for h in read_history(run)),
        "dataset": {"path": str(dataset), "tiles": n_tiles, "queries": counts["queries"], "pairs": counts["pairs"],
                    "positive_pairs": counts["positive_pairs"], "semipositive_pairs": counts["semipositive_pairs"],
                    "queries_per_split": counts["queries_per_split"]},
        "localization": {"top_k": loc["settings"]["top_k"], "queries": loc["queries"], "localized_share": loc["localized_share"],
                         "top1_positive_median_m": loc["top1_positive"]["refined"].get("median_m"),
                         "median_m": loc["refined"]["median_m"], "dis@1_refined_m": loc["dis@1_m"]["refined"],
                         "dis@1_retrieval_m": loc["dis@1_m"]["retrieval"],
                         "report": str(out / "localization" / REPORT_MD)},
        "reports": {k: str(out / f"report-{k}" / REPORT_MD) for k in results},
        "config": asdict(cfg),
        "seed": seed,
    }


def _lines(out: Path, cfg: DemoConfig, summary: dict) -> list[str]:
    """The result table `gtauav demo` prints."""
    d = summary["dataset"]
    lines = [
        f"world {cfg.world}, {cfg.size} px at {cfg.gsd} m"
        + ("" if cfg.satellite_season == "summer" else f", satellite side in {cfg.satellite_season}")
        + f"; {d['tiles']} tiles; {d['queries']} queries "
        f"({d['queries_per_split']['test']} test); {d['pairs']} pairs "
        f"({d['positive_pairs']} positive, {d['semipositive_pairs']} semi-positive)",
        "",
        f"{'model':<12} {'queries':>7} {'R@1':>7} {'R@5':>7} {'AP':>7} {'SDM@3':>7} {'Dis@1':>9}",
    ]
    for name, m in summary["models"].items():
        lines.append(f"{MODELS[name]:<12} {m['queries']:>7} {100 * m['recall@1']:>6.2f}% {100 * m['recall@5']:>6.2f}% "
                     f"{100 * m['ap']:>6.2f}% {100 * m['sdm@3']:>6.2f}% {m['dis@1']:>7.1f} m")
    lo = summary["localization"]
    lines += ["", f"localization (fine-tuned, top {lo['top_k']} tiles matched): "
                  f"{100 * lo['localized_share']:.1f}% of queries localized; median error {lo['median_m']:.1f} m (top-1 positive: "
                  f"{lo['top1_positive_median_m'] or float('nan'):.2f} m); Dis@1 {lo['dis@1_refined_m']:.1f} m "
                  f"refined vs {lo['dis@1_retrieval_m']:.1f} m retrieval only"]
    lines += ["", f"{BACKBONE}, ImageNet weights packaged with the project; fine-tuned {cfg.epochs} epochs "
                  f"in {summary['train_seconds'] / 60:.1f} min",
              f"reports: {out}/report-*/{REPORT_MD}, {out / 'localization' / REPORT_MD}; numbers: {out / SUMMARY_JSON}"]
    return lines
