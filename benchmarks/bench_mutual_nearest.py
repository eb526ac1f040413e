"""Mutual nearest neighbours of learned descriptors (XFeat's matcher, the default `--matcher xfeat`): the
compiled column argmax against numpy's ``argmax(axis=0)``, and the whole match against its numpy form.

    python benchmarks/bench_mutual_nearest.py [--features 2048] [--repeats 30]

Unit 64-d descriptors (XFeat's), seeded; both forms give the same pairs (checked here). Run alone on idle cores.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gtauav_build.matching.argmax import column_argmax  # noqa: E402
from gtauav_build.matching.features import mutual_nearest  # noqa: E402


def numpy_form(a, b, min_similarity):
    """mutual_nearest as numpy alone computes it (the peer)."""
    sim = a @ b.T
    best_b, best_a = sim.argmax(axis=1), sim.argmax(axis=0)
    ia = np.flatnonzero(best_a[best_b] == np.arange(len(a)))
    ib = best_b[ia]
    s = sim[ia, ib]
    keep = s > min_similarity
    return ia[keep], ib[keep], s[keep]


def best_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--features", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    for n in (args.features // 4, args.features):
        a, b = (rng.normal(size=(k, 64)).astype(np.float32) for k in (n, n - n // 10))
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        sim = a @ b.T
        assert (column_argmax(sim) == sim.argmax(axis=0)).all()
        ours, peer = mutual_nearest(a, b, 0.82), numpy_form(a, b, 0.82)
        assert all((x == y).all() for x, y in zip(ours, peer))
        col = best_ms(lambda: column_argmax(sim), args.repeats)
        col_np = best_ms(lambda: sim.argmax(axis=0), args.repeats)
        whole = best_ms(lambda: mutual_nearest(a, b, 0.82), args.repeats)
        whole_np = best_ms(lambda: numpy_form(a, b, 0.82), args.repeats)
        print(f"{len(a)} x {len(b)}: column argmax {col:.2f} ms (numpy {col_np:.2f}, {col_np / col:.1f}x); "
              f"mutual nearest {whole:.2f} ms (numpy form {whole_np:.2f}, {whole_np / whole:.1f}x)")


if __name__ == "__main__":
    main()
