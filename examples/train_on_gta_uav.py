"""Train and score a retrieval model on the official GTA-UAV release (or any folder in its layout).

ROOT holds what the release ships: satellite/ (tiles named {zoom}_{x}_{y} or
{zoom}_{offset}_{x}_{y}), drone/images/, and the meta files
{same,cross}-area-drone2sate-{train,test}.json; `gtauav export game4loc`
writes the same layout from a gtauav dataset. The release's pairs and IoU
weights are used as given. This script imports ROOT, scores the packaged
ImageNet EfficientNet-Lite0 zero-shot, fine-tunes it with weighted-InfoNCE and
mutually exclusive batches, and scores it again.

    python examples/train_on_gta_uav.py GTA-UAV/ work/ --split cross-area --steps 300
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from gtauav_build.bench.ablation import train_pair_counts
from gtauav_build.errors import GtauavError
from gtauav_build.evaluate.run import EvalOptions, evaluate
from gtauav_build.interop.game4loc_import import import_game4loc
from gtauav_build.learn.model import build_model
from gtauav_build.learn.train import TrainOptions, train

BACKBONE = "tf_efficientnet_lite0"  # its ImageNet weights install with the project (no download)


def line(name: str, m: dict) -> str:
    return (f"{name}: {m['queries']} queries, {m['gallery']} tiles: R@1 {100 * m['recall@1']:.2f}%  "
            f"R@5 {100 * m['recall@5']:.2f}%  AP {100 * m['ap']:.2f}%  SDM@3 {100 * m['sdm@3']:.2f}%  "
            f"Dis@1 {m['dis@1']:.1f} m")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path, help="a GTA-UAV release (satellite/, drone/images/, meta JSON files)")
    ap.add_argument("work", type=Path, help="folder for the imported dataset, the run and the reports")
    ap.add_argument("--split", choices=["same-area", "cross-area"], default="same-area")
    ap.add_argument("--img-size", type=int, default=96)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=300, help="optimizer steps of the fine-tune")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    dataset = a.work / "dataset"
    counts = import_game4loc(a.root, dataset, kind=a.split, overwrite=True)
    print(f"imported {counts.tiles} tiles, {counts.queries} drone images, {counts.pairs} pairs")

    scoring = EvalOptions(split="test")  # GTA-UAV's protocol: test queries against every tile
    torch.manual_seed(a.seed)
    zero_shot = build_model(BACKBONE, a.img_size, pretrained=True)
    m0 = evaluate(dataset, a.work / "zero-shot", scoring, model=zero_shot, overwrite=True)["metrics"]
    print(line("zero-shot", m0))

    # the CPU recipe of docs/training.md: early stages frozen, positive pairs, a warm temperature;
    # as many epochs as --steps asks for (the cosine schedule spans them)
    n_pairs = train_pair_counts(dataset)["positive"]
    epochs = max(1, round(a.steps * a.batch_size / n_pairs))
    opts = TrainOptions(backbone=BACKBONE, pretrained=True, freeze=2, img_size=a.img_size, batch_size=a.batch_size,
                        lr=1e-3, temperature=0.1, train_pairs="positive", epochs=epochs, eval_every=0, seed=a.seed)
    run = train(dataset, a.work / "run", opts, overwrite=True)
    print(f"fine-tuned {run.steps} steps on {run.train_pairs} training pairs")
    m1 = evaluate(dataset, a.work / "fine-tuned", scoring, checkpoint=a.work / "run" / "last.pt", overwrite=True)["metrics"]
    print(line("fine-tuned", m1))


if __name__ == "__main__":
    try:
        main()
    except GtauavError as exc:  # bad input: the one-line message, not a traceback
        sys.exit(f"error: {exc}")
