"""Speed and memory of the retrieval metrics.

    python benchmarks/bench_eval.py            # 10,000 queries x 14,640 tiles, 768-d
    python benchmarks/bench_eval.py --big      # also 100,000 x 100,000 (peak memory, in a child)

Embeddings are random unit vectors with planted positives (each query gets
1-8 positives made similar to it). Printed: our time for all metrics,
scoring included; the matrix product alone; and an official-style loop
(per query: argsort the row, isin, scikit-learn AP, SDM/Dis loops) on a
subset, extrapolated to all queries.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make(q, g, d, seed=0):
    rng = np.random.default_rng(seed)
    ge = rng.standard_normal((g, d), dtype=np.float32)
    ge /= np.linalg.norm(ge, axis=1, keepdims=True)
    positives = [rng.choice(g, size=rng.integers(1, 9), replace=False) for _ in range(q)]
    qe = rng.standard_normal((q, d), dtype=np.float32) * 0.05
    for i, p in enumerate(positives):
        qe[i] += ge[p[0]]
    qe /= np.linalg.norm(qe, axis=1, keepdims=True)
    return qe, ge, positives, rng.uniform(0, 11000, (q, 2)), rng.uniform(0, 11000, (g, 2))


def official_style(qe, ge, positives, qxy, gxy, n):
    from sklearn.metrics import average_precision_score

    t0 = time.perf_counter()
    scores = qe[:n] @ ge.T
    for i in range(n):
        index = np.argsort(scores[i])[::-1]
        good = np.isin(index, positives[i])
        average_precision_score(good.astype(int), np.arange(len(good), 0, -1))
        for k in (1, 3, 5):
            for j in range(k):
                np.sqrt(((qxy[i] - gxy[index[j]]) ** 2).sum())
    return (time.perf_counter() - t0) / n


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--big", action="store_true")
    ap.add_argument("--child", nargs=3, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    from gtauav_build import retrieval_metrics

    if args.child:
        q, g, d = args.child
        qe, ge, pos, qxy, gxy = make(q, g, d)
        t0 = time.perf_counter()
        m = retrieval_metrics(None, pos, qxy, gxy, query_emb=qe, gallery_emb=ge)
        print(f"{time.perf_counter() - t0:.1f} s, R@1 {m['recall@1']:.3f}")
        return

    qe, ge, pos, qxy, gxy = make(10000, 14640, 768)
    t0 = time.perf_counter()
    _ = qe @ ge.T
    mm = time.perf_counter() - t0
    t0 = time.perf_counter()
    m = retrieval_metrics(None, pos, qxy, gxy, query_emb=qe, gallery_emb=ge)
    ours = time.perf_counter() - t0
    per_q = official_style(qe, ge, pos, qxy, gxy, 500)
    print(f"10,000 x 14,640, 768-d: all metrics {ours:.2f} s (matrix product alone {mm:.2f} s); R@1 {m['recall@1']:.3f}")
    print(f"official-style loop: {per_q * 1000:.2f} ms per query -> {per_q * 10000:.1f} s for 10,000 "
          f"plus scoring; ours {ours / 10000 * 1000:.3f} ms per query ({per_q * 10000 / ours:.0f}x)")
    if args.big:
        proc = subprocess.Popen([sys.executable, __file__, "--child", "100000", "100000", "64"], stdout=subprocess.PIPE,
                                text=True, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
        print(f"100,000 x 100,000 (64-d): {proc.stdout.read().strip()}, peak RSS {usage.ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
