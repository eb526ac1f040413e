"""Does training in bf16 or fp16 hold up against fp32? Paired seeds on the quick demo's recipe (#39).

    gtauav demo --quick --out Q --epochs 1          # the quick demo's dataset (Q/dataset)
    python benchmarks/holdout_views.py Q/dataset --views 1000   # 1000 more views of its world: Q/holdout-1000/dataset
    python benchmarks/bench_precision.py Q/dataset --out PREC --seeds 0,1,2,3,4 --emulate --holdout Q/holdout-1000/dataset

Each (precision, seed) trains the demo's own recipe (pipeline/demo.py `train_options`: EfficientNet-Lite0,
96 px, --freeze 2, 20 epochs on the positive pairs) and is scored by eval's code on RUN/last.pt, in fp32,
as the demo scores it. Runs are kept under PREC/runs/<precision>-s<seed>/ and a rerun skips finished ones.

--emulate trains bf16 and fp16 with learn/emulate.py (their values, fp32's kernels; runs under
PREC/runs/<precision>-emulated-s<seed>/): on a CPU without native bf16 or fp16 a step runs about 1.4x
fp32's time instead of 10x, and the numbers are a GPU's (fp32 accumulation, one rounding) rather than
those of torch's reference CPU kernel, whose convolution backward rounds along the way.

--holdout HOLD scores every run on HOLD's test queries too (benchmarks/holdout_views.py builds more views of
the demo's world, all in the test split): on the demo's 105 test queries one query is a point of R@1, and
seeds' gaps of 8 points there came to about 1 on 892 held-out queries.

Printed: R@1 and AP per seed; fp32's own spread over seeds (the yardstick); per reduced precision, the
gap to fp32 paired by seed (fp32 minus it, so positive means fp32 is better) with its standard error,
the worst seed, and the verdict of the issue's targets (mean gap at most 1.5 points, no seed more than 4
points below its fp32 pair). Accuracy does not depend on load; the seconds do: run alone to quote them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MAX_MEAN_GAP, MAX_SEED_GAP = 1.5, 4.0  # points of R@1 / AP (#39's targets)


def one_run(dataset: Path, out: Path, precision: str, seed: int, emulate: bool = False,
            holdout: tuple[Path, dict] | None = None) -> dict:
    """Train and score one (precision, seed), or read its result.json when it is done (scoring it on
    ``holdout`` too when it was scored on none or on another).

    Args:
        dataset: the quick demo's dataset.
        out: the benchmark's folder (runs/ under it).
        precision: fp32, bf16 or fp16.
        seed: the training's seed.
        emulate: train a reduced precision under learn/emulate.py's fp32 kernels (its own run folder).
        holdout: (the held-out queries' dataset, its pair and query fingerprints), or None.
    """
    import contextlib

    from gtauav_build.bench.ablation import holdout_figures
    from gtauav_build.evaluate.run import EvalOptions, evaluate
    from gtauav_build.learn.emulate import reduced_precision_kernels
    from gtauav_build.learn.train import read_history, train
    from gtauav_build.pipeline.demo import QUICK, train_options
    from gtauav_build.tables.atomic import write_text_atomic

    emulate = emulate and precision != "fp32"
    folder = out / "runs" / f"{precision}{'-emulated' if emulate else ''}-s{seed}"
    done = folder / "result.json"
    if done.exists():
        row = json.loads(done.read_text())
        if holdout is not None and row.get("holdout_data") != holdout[1]:  # scored on none or on other queries
            row = {k: v for k, v in row.items() if not k.startswith("holdout")}
            row.update(holdout_figures(folder, holdout))
            write_text_atomic(done, json.dumps(row, indent=2) + "\n")
        return row
    opts = train_options(QUICK, seed, precision=precision)
    history = read_history(folder)
    if not (history and history[-1]["epoch"] == opts.epochs - 1):
        with reduced_precision_kernels() if emulate else contextlib.nullcontext():
            train(dataset, folder, opts, resume=(folder / "last.pt").exists())
        history = read_history(folder)
    res = evaluate(dataset, folder / "eval", EvalOptions(), checkpoint=folder / "last.pt", overwrite=True)
    row = {"precision": precision, "kernels": "emulated" if emulate else "native", "seed": seed,
           "recall@1": res["metrics"]["recall@1"], "ap": res["metrics"]["ap"],
           "queries": res["metrics"]["queries"], "train_seconds": sum(h.get("seconds", 0.0) for h in history),
           "final_loss": history[-1]["loss"], "temperature": history[-1]["temperature"]}
    if holdout is not None:
        row.update(holdout_figures(folder, holdout))
    write_text_atomic(done, json.dumps(row, indent=2) + "\n")
    return row


def verdict(gaps: dict) -> str:
    """The issue's targets on one metric's paired gaps (points)."""
    ok = gaps["mean"] <= MAX_MEAN_GAP and gaps["worst"] <= MAX_SEED_GAP
    return "holds" if ok else "does not hold"


def gaps_of(base: np.ndarray, other: np.ndarray) -> dict:
    """fp32 minus ``other`` per seed, in points: mean, its standard error, the worst seed."""
    from gtauav_build.bench.ablation import effect

    e = effect(100 * base, 100 * other, "recall@1")  # a metric where higher is better: base - other
    return {**e, "worst": float(np.max(100 * (base - other)))}


def _print_runs(rows: dict, seeds: list, precisions: list, metrics: list) -> None:
    short = {"recall@1": "R@1", "ap": "AP", "holdout_recall@1": "hR@1", "holdout_ap": "hAP"}
    print(f"\n{'seed':>4} " + " ".join(f"{p + ' ' + short[m]:>13}" for p in precisions for m in metrics)
          + " " + " ".join(f"{p + ' s':>8}" for p in precisions))
    for s in seeds:
        print(f"{s:>4} " + " ".join(f"{100 * rows[p, s][m]:>12.2f}%" for p in precisions for m in metrics)
              + " " + " ".join(f"{rows[p, s]['train_seconds']:>8.0f}" for p in precisions))


def _print_gaps(rows: dict, seeds: list, precisions: list, metric: str) -> dict:
    """Print and return each reduced precision's paired gap to fp32 on ``metric``."""
    ref = np.array([rows["fp32", s][metric] for s in seeds])
    print(f"\n{metric}: fp32 {100 * ref.mean():.2f}% mean, {100 * ref.std(ddof=1):.2f} points sd over seeds "
          "(the yardstick)" if len(seeds) > 1 else f"\n{metric}: fp32 {100 * ref.mean():.2f}%")
    out = {}
    for p in precisions:
        if p == "fp32":
            continue
        other = np.array([rows[p, s][metric] for s in seeds])
        g = gaps_of(ref, other)
        out[f"{p} {metric}"] = {**g, "target": verdict(g)}
        print(f"  {p}: {100 * other.mean():.2f}% mean; gap to fp32 {g['mean']:+.2f} +- {g['se']:.2f} points "
              f"(se), worst seed {g['worst']:+.2f}; {g['verdict']} beyond 2 se; target "
              f"(<= {MAX_MEAN_GAP}, worst <= {MAX_SEED_GAP}): {verdict(g)}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--precisions", default="fp32,bf16,fp16")
    ap.add_argument("--emulate", action="store_true",
                    help="train bf16 / fp16 under learn/emulate.py: their values, fp32's kernels (a CPU without native "
                         "bf16 or fp16 runs them about 10x slower than fp32; emulated about 1.4x)")
    ap.add_argument("--holdout", type=Path, default=None, metavar="HOLD",
                    help="also score every run on HOLD's test queries (benchmarks/holdout_views.py: more views of "
                         "the demo's world); the demo's own test split is about 105 queries")
    args = ap.parse_args()
    from gtauav_build.log import configure

    configure(0)
    seeds = [int(s) for s in args.seeds.split(",")]
    precisions = [p.strip() for p in args.precisions.split(",")]
    holdout = None
    if args.holdout:
        from gtauav_build.dataset import Dataset

        holdout = (args.holdout, Dataset(args.holdout).fingerprints(("pairs", "queries")))
    rows = {(p, s): one_run(args.dataset, args.out, p, s, args.emulate, holdout) for s in seeds for p in precisions}
    metrics = ["recall@1", "ap"] + (["holdout_recall@1", "holdout_ap"] if holdout else [])
    _print_runs(rows, seeds, precisions, metrics)
    summary = {"dataset": str(args.dataset), "holdout": str(args.holdout) if holdout else None, "seeds": seeds,
               "emulated": args.emulate, "runs": list(rows.values()), "gaps": {}}
    for metric in metrics:
        summary["gaps"].update(_print_gaps(rows, seeds, precisions, metric))
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
