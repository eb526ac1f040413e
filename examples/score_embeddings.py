"""Score your own model on a gtauav dataset with the Python API: pair poses, embed, rank, report.

Give one embedding per drone image and per tile (any model, any dimension);
the metrics are GTA-UAV's (Recall@K, AP, SDM@K, Dis@K; docs/metrics.md),
computed in chunks from the ranks. This example embeds with a colour
histogram, a stand-in for your network.

    python examples/score_embeddings.py DATASET poses.csv
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from gtauav_build.errors import GtauavError
from gtauav_build.evaluate.metrics import rank_queries, summarize
from gtauav_build.evaluate.run import EvalOptions, select
from gtauav_build.pairing.build import PairOptions, build_pairs


def embed(path: Path) -> np.ndarray:
    """A 64-d unit vector per image: a 4 x 4 x 4 RGB histogram (replace with your model)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    h = cv2.calcHist([img], [0, 1, 2], None, [4, 4, 4], [0, 256] * 3).ravel()
    return h / (np.linalg.norm(h) + 1e-12)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path, help="a tiled dataset with drone/images/")
    ap.add_argument("poses", type=Path, help="pose CSV (docs/poses.md)")
    ap.add_argument("--pos", type=float, default=0.39)
    ap.add_argument("--semi", type=float, default=0.14)
    a = ap.parse_args(argv)

    build_pairs(a.dataset, a.poses, PairOptions(pos=a.pos, semi=a.semi), overwrite=True)
    es = select(a.dataset, EvalOptions(split="test"))  # test queries with a positive, the whole gallery
    queries = np.stack([embed(a.dataset / "drone" / "images" / name) for name in es.query_images])
    gallery = np.stack([embed(a.dataset / path) for path in es.tile_paths])
    per = rank_queries(None, es.positives, es.query_xy, es.tile_xy, query_emb=queries, gallery_emb=gallery)
    m = summarize(per, len(gallery))
    print(f"{m['queries']} queries, {m['gallery']} tiles: R@1 {100 * m['recall@1']:.2f}%  R@5 {100 * m['recall@5']:.2f}%  "
          f"AP {100 * m['ap']:.2f}%  SDM@3 {100 * m['sdm@3']:.2f}%  Dis@1 {m['dis@1']:.1f} m")


if __name__ == "__main__":
    try:
        main()
    except GtauavError as exc:  # bad input: the one-line message, not a traceback
        sys.exit(f"error: {exc}")
