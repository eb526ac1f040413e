"""`gtauav bench ablation`: the paper's Tables 2 and 5 in miniature, with seeds and a verdict.

A grid of training runs on one dataset, each differing from a baseline in one
factor, all with the same recipe (the CPU recipe of docs/training.md) and the
same budget of optimizer steps, so a config that trains on fewer pairs gets
more epochs, not less compute. Every run is scored with eval's own code.

Factors (baseline first):
    loss      wi5 (weighted-InfoNCE, k = 5), wi1, wi20, infonce, triplet
    sampling  mes (mutually exclusive), geo (mutually exclusive batches of geographic neighbours), mined
              (mutually exclusive batches of the model's hard negatives, mined each epoch), random
    pairs     pos+semi (positive + semi-positive), pos (positive only)

Effect of a config = baseline minus config, paired by seed (the same seed
draws the same world of batches up to the factor), for each metric with its
sign set so that positive means "the baseline is better" (Dis@1: lower is
better). Verdict per claim: "holds" when the mean effect exceeds twice its
standard error over seeds, "reversed" when it is below minus twice, else
"within noise" (always so with one seed).

Held-out queries (``holdout``): a second dataset whose test queries every run
is scored on too (its figures prefixed ``holdout_``, with their own effects and
verdicts). A dataset's own test split can be small (the quick demo's is about
105 queries, where one query is a point of R@1 and equal models differ by
several points); more queries of the same world tell configs apart sooner.

Resume: DIR/runs/CONFIG-sSEED/ holds the run (train's own resume) and, once
scored, result.json; a rerun skips scored runs and resumes unfinished ones.
DIR/grid.json records the recipe and the fingerprints of the pair and query
tables: a rerun on a dataset paired again since is refused, so no effect is
ever computed between runs trained on different pairs.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..dataset import Dataset
from ..errors import DatasetError, UsageError
from ..evaluate.run import EvalOptions, evaluate
from ..log import configure, get_logger
from ..orphans import die_with_parent
from ..tables.atomic import atomic_path, write_text_atomic
from ..tables.geoparquet import write_table
from ..tables.lock import locked
from ..tables.reports import ABLATION_PNG, GRID_JSON, LAST_PT, RUNS, RUNS_PARQUET, SUMMARY_JSON, SUMMARY_MD, check_written

log = get_logger("bench")

FACTORS: dict[str, dict[str, dict]] = {
    "loss": {
        "wi5": {"loss": "weighted-infonce", "k": 5.0},
        "wi1": {"loss": "weighted-infonce", "k": 1.0},
        "wi20": {"loss": "weighted-infonce", "k": 20.0},
        "infonce": {"loss": "infonce"},
        "triplet": {"loss": "triplet"},
    },
    "sampling": {v: {"sampler": v} for v in ("mes", "geo", "mined", "random")},
    "pairs": {"pos+semi": {"train_pairs": "positive+semipositive"}, "pos": {"train_pairs": "positive"}},
}
BASELINE = {"loss": "wi5", "sampling": "mes", "pairs": "pos+semi"}
FULL_GRID = [f"{f}={v}" for f, values in FACTORS.items() for v in values if v != BASELINE[f]]
QUICK_GRID = ["loss=infonce", "sampling=random"]
CLAIMS = {  # config -> the paper's claim that the baseline beats it
    "loss=infonce": "weighted-InfoNCE (k = 5) beats plain InfoNCE (Table 2)",
    "sampling=random": "mutually exclusive sampling beats random batches (Table 2)",
    "sampling=geo": "mutually exclusive batches lose nothing without geographic neighbours (Sample4Geo's GPS "
                    "sampling; reversed means the neighbours help)",
    "sampling=mined": "mutually exclusive batches lose nothing without mined hard negatives (Sample4Geo's "
                      "similarity sampling; reversed means the hard negatives help)",
    "loss=wi1": "k = 5 beats k = 1 (Table 5)",
    "loss=wi20": "k = 5 beats k = 20 (Table 5)",
    "loss=triplet": "weighted-InfoNCE beats the triplet loss",
    "pairs=pos": "training on semi-positive pairs too beats positives only",
}
METRICS = ("recall@1", "recall@5", "ap", "sdm@3", "dis@1")
HOLDOUT = "holdout_"  # the prefix of a figure scored on the held-out queries
HOLDOUT_METRICS = tuple(HOLDOUT + m for m in METRICS)
LOWER_IS_BETTER = {"dis@1", HOLDOUT + "dis@1"}


@dataclass
class Recipe:
    """The training recipe every run of an ablation shares (one factor varies per config)."""
    backbone: str = "tf_efficientnet_lite0"
    pretrained: bool = True
    freeze: int = 2
    img_size: int = 96
    batch_size: int = 32
    lr: float = 1e-3
    temperature: float = 0.1
    steps: int = 270  # optimizer steps per run, whatever its pairs


QUICK = Recipe()
FULL = Recipe(steps=800)


def parse_grid(text: str | None, quick: bool) -> list[str]:
    """'loss=infonce,sampling=random' -> the configs (baseline first); one-line errors naming the choices."""
    items = [t.strip() for t in text.split(",") if t.strip()] if text else (QUICK_GRID if quick else FULL_GRID)
    configs = ["baseline"]
    for item in items:
        factor, eq, value = item.partition("=")
        if not eq or factor not in FACTORS:
            raise UsageError(f"--grid {item!r}: give FACTOR=VALUE with FACTOR one of {', '.join(FACTORS)}")
        if value not in FACTORS[factor]:
            raise UsageError(f"--grid {item!r}: {factor} takes {', '.join(FACTORS[factor])}")
        if value != BASELINE[factor] and item not in configs:
            configs.append(item)
    return configs


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' -> [0, 1, 2]: the seeds each config runs with (distinct whole numbers)."""
    try:
        seeds = [int(t) for t in str(text).split(",") if t.strip()]
    except ValueError:
        raise UsageError(f"--seeds {text!r}: give whole numbers separated by commas, e.g. 0,1,2") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds {text!r}: give one or more distinct whole numbers, e.g. 0,1,2")
    return seeds


def config_settings(config: str) -> dict:
    """The TrainOptions fields of a config: the baseline's, with one factor changed."""
    chosen = dict(BASELINE)
    if config != "baseline":
        factor, _, value = config.partition("=")
        chosen[factor] = value
    settings = {}
    for factor, value in chosen.items():
        settings.update(FACTORS[factor][value])
    return settings


def train_pair_counts(dataset: Path) -> dict[str, int]:
    """Training pairs in the train split: positives only, and positives plus semi-positives."""
    return pair_counts(dataset, "train")


def pair_counts(dataset: Path, split: str) -> dict[str, int]:
    """Pairs in one split ("train" or "test"): positives only, and positives plus semi-positives."""
    pairs = Dataset(dataset).read("pairs", ["label", "split"])
    labels = np.asarray(pairs.column("label").to_pylist(), dtype=object)
    inside = np.asarray(pairs.column("split").to_pylist(), dtype=object) == split
    pos = int(np.sum(inside & (labels == "positive")))
    return {"positive": pos, "positive+semipositive": int(np.sum(inside))}


@locked("out", reads=("dataset", "holdout"))
def run_ablation(dataset: Path, out: Path, configs: list[str], seeds: list[int], recipe: Recipe,
                 jobs: int = 1, overwrite: bool = False, holdout: Path | None = None) -> dict:
    """`gtauav bench ablation`: train and score every (config, seed) run, resuming finished ones.

    Args:
        dataset: the paired dataset; a reader lock is held on it.
        out: the bench folder (runs/, grid.json, runs.parquet, summary.json, summary.md).
        configs: the configurations; the first is the baseline the others are compared with.
        seeds: the seeds every configuration runs with.
        recipe: the training recipe every run shares.
        jobs: runs at once (each with its share of the cores).
        overwrite: start a grid anew over one of other settings or data.
        holdout: a second paired dataset whose test queries every run is scored on too (a reader lock is held
            on it); runs scored before on none or on other held-out queries are scored again, not retrained.

    Returns:
        summary.json's content.

    Raises:
        UsageError, DatasetError: a bad grid, a grid begun on other pairs, or held-out queries that are the
            dataset's own or have no positive test pair.
    """
    dataset, out = Path(dataset), Path(out)
    ds = Dataset(dataset)
    ds.require("pairing")
    counts = train_pair_counts(dataset)
    if counts["positive"] < recipe.batch_size:
        raise DatasetError(f"{dataset}: {counts['positive']} positive train pairs cannot fill one batch of "
                           f"{recipe.batch_size}; build a dataset with more train poses")
    data = ds.fingerprints(("pairs", "queries"))
    held = _holdout_fingerprint(dataset, data, holdout) if holdout is not None else None
    grid_file = out / GRID_JSON
    if grid_file.exists() and not overwrite:
        _check_same_grid(json.loads(grid_file.read_text()), out, dataset, recipe, data)
    if overwrite and (out / RUNS).exists():
        shutil.rmtree(out / RUNS)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(grid_file, json.dumps(
        {"dataset": str(dataset), "configs": configs, "seeds": seeds, "recipe": asdict(recipe),
         "train_pairs": counts, "train_data": data,
         "holdout": {"dataset": str(holdout), "data": held} if held else None}, indent=2) + "\n")
    scoring = (holdout, held) if held else None
    tasks = [(c, s) for c in configs for s in seeds]
    todo = [t for t in tasks if not _scored(run_dir(out, *t), held)]
    log.info(f"{len(tasks)} runs ({len(configs)} configs x {len(seeds)} seeds); {len(tasks) - len(todo)} done already")
    devices = _devices(jobs)
    if len(devices) == 1:
        for i, (config, seed) in enumerate(todo):
            log.info(f"[{i + 1}/{len(todo)}] {config}, seed {seed}")
            one_run(dataset, out, config, seed, recipe, counts, devices[0], scoring)
    elif todo:
        shares = [todo[i::len(devices)] for i in range(len(devices))]
        with ProcessPoolExecutor(len(devices), mp_context=mp.get_context("spawn"),
                                 initializer=die_with_parent) as pool:
            futures = [pool.submit(_worker, dataset, out, share, recipe, counts, dev, len(devices), scoring)
                       for share, dev in zip(shares, devices) if share]
            for f in futures:
                f.result()
    rows = [json.loads((run_dir(out, c, s) / "result.json").read_text()) for c, s in tasks]
    return summarize(out, rows, configs, seeds, recipe)


def _check_same_grid(before: dict, out: Path, dataset: Path, recipe: Recipe, data: dict) -> None:
    """Refuse to add runs to a grid of another recipe, dataset or set of pairs (one line naming which)."""
    fix = "give another --out, or --overwrite to start over"
    if before.get("recipe") != asdict(recipe) or before.get("dataset") != str(dataset):
        raise UsageError(f"{out} holds runs of another recipe or dataset; {fix}")
    if before.get("train_data") != data:
        changed = [n for n in data if (before.get("train_data") or {}).get(n) != data[n]]
        raise UsageError(f"{out} holds runs trained on other pairs ({', '.join(f'{n}.parquet' for n in changed)} "
                         f"changed since they ran: the dataset was paired again); their scores cannot be set "
                         f"against new runs; {fix}")


def run_dir(out: Path, config: str, seed: int) -> Path:
    """The folder of one run.

    Args:
        out: the bench folder.
        config: the configuration's name.
        seed: the run's seed.

    Returns:
        OUT/runs/<config>-s<seed>.
    """
    return Path(out) / RUNS / f"{config.replace('=', '-')}-s{seed}"


def _devices(jobs: int) -> list[str]:
    import torch

    if torch.cuda.is_available():
        n = torch.cuda.device_count()
        return [f"cuda:{i}" for i in range(min(max(1, jobs), n))]
    return ["cpu"] * max(1, jobs)


def _worker(dataset, out, share, recipe, counts, device, n_jobs, scoring):
    import torch

    configure(-1)
    if device == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // n_jobs))
    for config, seed in share:
        one_run(dataset, out, config, seed, recipe, counts, device, scoring)


def _holdout_fingerprint(dataset: Path, data: dict, holdout: Path) -> dict:
    """The held-out dataset's pair and query fingerprints, once it is checked to be paired, to have positive
    test pairs, and not to be ``dataset`` itself (whose fingerprints are ``data``)."""
    hds = Dataset(holdout)
    hds.require("pairing")
    held = hds.fingerprints(("pairs", "queries"))
    if held == data:
        raise UsageError(f"--holdout {holdout}: holds the same pairs and queries as {dataset}; give a dataset of "
                         "other queries (e.g. more views of the same world, docs/ablation.md)")
    if not pair_counts(holdout, "test")["positive"]:
        raise DatasetError(f"--holdout {holdout}: no positive pair in its test split, so no query of it can be "
                           "scored; pair it with test queries (e.g. `gtauav pair --test-fraction 1`)")
    return held


def _scored(folder: Path, held: dict | None) -> bool:
    """Whether a run's result.json is there and, with held-out queries, was scored on these."""
    done = folder / "result.json"
    if not done.exists():
        return False
    return held is None or json.loads(done.read_text()).get("holdout_data") == held


def one_run(dataset: Path, out: Path, config: str, seed: int, recipe: Recipe, counts: dict, device: str,
            scoring: tuple[Path, dict] | None = None) -> dict:
    """Train (or resume) one config and seed, score it with eval, write its result.json; a trained and scored run
    is only scored again, on the held-out queries.

    Args:
        dataset: the paired dataset.
        out: the bench folder.
        config: the configuration's name.
        seed: the seed.
        recipe: the shared training recipe.
        counts: the dataset's pair counts, recorded with the result.
        device: the torch device.
        scoring: (the held-out dataset, its fingerprints), or None.

    Returns:
        The run's result row (config, seed, steps taken, headline metrics).
    """
    from ..learn.train import TrainOptions, read_history, train

    folder = run_dir(out, config, seed)
    if (folder / "result.json").exists() and scoring is not None:  # trained and scored: held-out queries only
        row = {k: v for k, v in json.loads((folder / "result.json").read_text()).items() if not k.startswith(HOLDOUT)}
        row.update(holdout_figures(folder, scoring, None if device == "cpu" else device))
        write_text_atomic(folder / "result.json", json.dumps(row, indent=2) + "\n")
        return row
    settings = config_settings(config)
    n_pairs = counts[settings.get("train_pairs", "positive+semipositive")]
    epochs = max(1, round(recipe.steps * recipe.batch_size / n_pairs))
    if epochs * (n_pairs // recipe.batch_size) > 1.5 * recipe.steps:
        log.warning(f"{config}: one epoch of {n_pairs} pairs is {n_pairs // recipe.batch_size} steps, more than the "
                    f"budget of {recipe.steps}; the run takes whole epochs ({SUMMARY_MD} gives the steps each took)")
    opts = TrainOptions(backbone=recipe.backbone, pretrained=recipe.pretrained, freeze=recipe.freeze,
                        img_size=recipe.img_size, batch_size=recipe.batch_size, lr=recipe.lr,
                        temperature=recipe.temperature, epochs=epochs, seed=seed, eval_every=0,
                        device=None if device == "cpu" else device)
    opts = replace(opts, **settings)
    t0 = time.perf_counter()
    train(dataset, folder, opts, resume=(folder / LAST_PT).exists())
    history = read_history(folder)
    # no example figure per run: a grid's runs are compared in summary.md and ablation.png
    res = evaluate(dataset, folder / "eval", EvalOptions(device=opts.device, examples=0), checkpoint=folder / LAST_PT,
                   overwrite=True)
    row = {"config": config, "seed": seed, "epochs": epochs, "steps": history[-1]["step"],
           **{k: v for k, v in settings.items()},
           **{k: v for k, v in res["metrics"].items() if not isinstance(v, (dict, list))},
           "train_seconds": sum(h.get("seconds", 0.0) for h in history),
           "wall_seconds": time.perf_counter() - t0,
           "images_per_s": float(np.mean([h["images_per_s"] for h in history if h.get("images_per_s")]))}
    if scoring is not None:
        row.update(holdout_figures(folder, scoring, opts.device))
    write_text_atomic(folder / "result.json", json.dumps(row, indent=2) + "\n")
    return row


def holdout_figures(folder: Path, scoring: tuple[Path, dict], device: str | None = None) -> dict:
    """A run's scalar figures on held-out queries (prefixed ``holdout_``) and their fingerprints (``holdout_data``:
    a run scored on other held-out queries is told by them); benchmarks/bench_precision.py scores with it too.

    Args:
        folder: the run folder (its last.pt; the report goes to eval-holdout/).
        scoring: (the held-out dataset, its pair and query fingerprints).
        device: the torch device (None: eval's own choice).
    """
    holdout, held = scoring
    res = evaluate(holdout, folder / "eval-holdout", EvalOptions(device=device, examples=0),
                   checkpoint=folder / LAST_PT, overwrite=True)
    return {**{HOLDOUT + k: v for k, v in res["metrics"].items() if not isinstance(v, (dict, list))},
            "holdout_data": held}


def effect(base: np.ndarray, other: np.ndarray, metric: str) -> dict:
    """The paired effect of a configuration against the baseline on one metric.

    Args:
        base, other: the metric per seed (same seeds, same order).
        metric: the metric's name (its direction: Dis@K is better lower).

    Returns:
        {mean, std, se, n, verdict} of baseline minus other per seed, signed so that positive means the baseline
        is better (Dis@K included); the verdict is "holds" or "reversed" beyond 2 standard errors, else "within
        noise".
    """
    d = (other - base) if metric in LOWER_IS_BETTER else (base - other)
    n = len(d)
    mean = float(np.mean(d))
    std = float(np.std(d, ddof=1)) if n > 1 else math.nan
    se = std / math.sqrt(n) if n > 1 else math.nan
    if n < 2:
        verdict = "within noise"
    elif mean > 2 * se:
        verdict = "holds"
    elif mean < -2 * se:
        verdict = "reversed"
    else:
        verdict = "within noise"
    return {"mean": mean, "std": std, "se": se, "n": n, "verdict": verdict}


def summarize(out: Path, rows: list[dict], configs: list[str], seeds: list[int], recipe: Recipe) -> dict:
    """Per-config means, paired effects against the baseline with their verdicts, and the summary files.

    Args:
        out: the bench folder (summary.json, summary.md written there).
        rows: every run's result row.
        configs: the configurations, baseline first.
        seeds: the seeds.
        recipe: the shared recipe (its budget and the steps each run took go in the summary).

    Returns:
        summary.json's content.
    """
    keys = [k for k in dict.fromkeys(k for r in rows for k in r) if k != "holdout_data"]
    write_table(out / RUNS_PARQUET, {k: [r.get(k) for r in rows] for k in keys})
    check_written(out / RUNS_PARQUET)
    by = {(r["config"], r["seed"]): r for r in rows}
    # every run scored on the same held-out queries (a grid switched to others part way shows none)
    held = rows[0].get("holdout_data") is not None and all(r.get("holdout_data") == rows[0]["holdout_data"] for r in rows)
    metrics = METRICS + (HOLDOUT_METRICS if held else ())
    table = {c: {m: np.array([by[c, s][m] for s in seeds], float) for m in metrics} for c in configs}
    effects = {c: {m: effect(table["baseline"][m], table[c][m], m) for m in metrics} for c in configs[1:]}
    write_text_atomic(out / SUMMARY_MD, _markdown(rows, table, effects, configs, seeds, recipe))
    _plot(out / ABLATION_PNG, table, configs)
    summary = {"configs": configs, "seeds": seeds, "budget_steps": recipe.steps,
               "queries": int(rows[0]["queries"]),
               "holdout_queries": int(rows[0][HOLDOUT + "queries"]) if held else None,
               "steps": {c: sorted({r["steps"] for r in rows if r["config"] == c}) for c in configs},
               "mean": {c: {m: float(v.mean()) for m, v in t.items()} for c, t in table.items()},
               "std": {c: {m: float(v.std(ddof=1)) if len(v) > 1 else None for m, v in t.items()}
                       for c, t in table.items()},
               "effects": effects, "claims": {c: CLAIMS[c] for c in configs[1:]}}
    write_text_atomic(out / SUMMARY_JSON, json.dumps(summary, indent=2) + "\n")
    return summary


def _pm(v: np.ndarray, metric: str) -> str:
    scale, unit = (1, " m") if metric.endswith("dis@1") else (100, "")
    std = f" ± {scale * v.std(ddof=1):.1f}" if len(v) > 1 else ""
    return f"{scale * v.mean():.1f}{std}{unit}"


def _span(values) -> str:
    values = sorted(set(values))
    return str(values[0]) if len(values) == 1 else f"{values[0]}-{values[-1]}"


def _metric_label(m: str) -> str:
    return m.upper() if m == "ap" else m.replace("recall", "R").replace("sdm", "SDM").replace("dis", "Dis")


def _markdown(rows, table, effects, configs, seeds, recipe) -> str:
    per_run = np.mean([r["train_seconds"] for r in rows])
    lines = [
        "# Ablation", "",
        f"Recipe: {recipe.backbone} {'(ImageNet, packaged) ' if recipe.pretrained else ''}"
        f"--freeze {recipe.freeze}, {recipe.img_size} px, batch {recipe.batch_size}, lr {recipe.lr}, "
        f"initial temperature {recipe.temperature}, a budget of {recipe.steps} optimizer steps per run in whole "
        f"epochs (at least one): the runs took {_span(r['steps'] for r in rows)} steps. "
        f"Seeds {', '.join(map(str, seeds))}; {len(rows)} runs, {per_run / 60:.1f} min of training each on average, "
        f"{sum(r['wall_seconds'] for r in rows) / 60:.0f} min in all (training + eval).", ""]
    epochs = {r["config"]: r["epochs"] for r in rows}
    held = HOLDOUT_METRICS[0] in table["baseline"]
    for prefix, name in [("", "the dataset's test queries"), (HOLDOUT, "the held-out queries")][:1 + held]:
        metrics = [prefix + m for m in METRICS]
        lines += [f"Scored on {name} ({int(rows[0][prefix + 'queries'])}); mean ± standard deviation over seeds "
                  "(R@1, R@5, AP, SDM@3 in %):", "",
                  "| config | epochs | steps | " + " | ".join(_metric_label(m) for m in METRICS) + " |",
                  "|---|---|---|" + "---|" * len(METRICS)]
        for c in configs:
            steps = _span(r["steps"] for r in rows if r["config"] == c)
            lines.append(f"| {c} | {epochs[c]} | {steps} | " + " | ".join(_pm(table[c][m], m) for m in metrics) + " |")
        lines.append("")
    lines += ["Effects: baseline minus config, paired by seed, mean ± standard error "
              "(positive = the baseline is better; points of %, metres for Dis@1"
              + ("; `holdout_` on the held-out queries" if held else "") + "):", ""]
    for c in configs[1:]:
        parts = []
        for m in effects[c]:
            e = effects[c][m]
            scale = 1 if m.endswith("dis@1") else 100
            se = "" if math.isnan(e["se"]) else f" ± {scale * e['se']:.1f}"
            parts.append(f"{m} {scale * e['mean']:+.1f}{se} ({e['verdict']})")
        held_verdict = (f"; held out: R@1 {effects[c][HOLDOUT + 'recall@1']['verdict']}, "
                        f"AP {effects[c][HOLDOUT + 'ap']['verdict']}") if held else ""
        lines.append(f"- **{CLAIMS[c]}**: R@1 {effects[c]['recall@1']['verdict']}, AP {effects[c]['ap']['verdict']}"
                     f"{held_verdict}. " + "; ".join(parts))
    lines += ["", "Verdict: holds when the mean effect is above twice its standard error over seeds, reversed when "
              "below minus twice, within noise otherwise (always with one seed).", ""]
    return "\n".join(lines)


def _plot(path: Path, table, configs) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = ("recall@1", "ap", "dis@1") + ((HOLDOUT + "recall@1", HOLDOUT + "ap") if HOLDOUT + "ap" in table[configs[0]]
                                           else ())
    fig, axes = plt.subplots(1, len(shown), figsize=(1 + (1 + 0.45 * len(configs)) * len(shown), 3.6))
    for ax, m in zip(axes, shown):
        scale = 1 if m.endswith("dis@1") else 100
        means = [scale * table[c][m].mean() for c in configs]
        errs = [scale * table[c][m].std(ddof=1) if len(table[c][m]) > 1 else 0 for c in configs]
        ax.bar(range(len(configs)), means, yerr=errs, capsize=4, color=["#4c72b0"] + ["#999999"] * (len(configs) - 1))
        for i, c in enumerate(configs):
            ax.plot([i] * len(table[c][m]), scale * table[c][m], "k.", ms=4)
        ax.set_xticks(range(len(configs)), configs, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"{m.replace(HOLDOUT, 'held-out ')} ({'m' if m.endswith('dis@1') else '%'})", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
