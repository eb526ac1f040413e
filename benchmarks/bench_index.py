"""Gallery search at city scale: exact search against faiss HNSW, on random unit embeddings.

    python benchmarks/bench_index.py                        # 1,000,000 x 320-d, 200 queries, top 20
    python benchmarks/bench_index.py --n 200000 --dim 128

Random Gaussian vectors made unit: the hardest case for an approximate index (no
clusters to exploit); real embeddings are easier. Queries are gallery vectors
plus noise (a photo's embedding near its tile's), so the top 20 is meaningful.
Prints, against exact search (numpy, and faiss's flat index: what `gtauav index`
uses), per-query time one photo at a time and in batches (`gtauav locate` asks
for a folder's photos at once), and the recall@20, build time and memory of an
HNSW graph (faiss, on --hnsw-n vectors) at several efSearch. Run it alone on
idle cores.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from gtauav_build.locate.index import HNSW_EF_CONSTRUCTION, HNSW_M, build_hnsw, exact_top_k  # noqa: E402


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--dim", type=int, default=320)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--k", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hnsw-n", type=int, default=100_000, help="vectors the HNSW graph is built on")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    g = rng.standard_normal((a.n, a.dim), dtype=np.float32)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    q = g[rng.choice(a.n, a.queries, replace=False)] + 0.05 * rng.standard_normal((a.queries, a.dim), dtype=np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    print(f"{a.n:,} x {a.dim}-d gallery ({g.nbytes / 1e9:.2f} GB), {a.queries} queries, top {a.k}; RSS {rss_mb():.0f} MB")
    rows = None  # the whole gallery

    t0 = time.perf_counter()
    _, truth = exact_top_k(q, g, rows, a.k)
    batch = (time.perf_counter() - t0) / a.queries
    t0 = time.perf_counter()
    for i in range(min(20, a.queries)):
        exact_top_k(q[i:i + 1], g, rows, a.k)
    single = (time.perf_counter() - t0) / min(20, a.queries)
    print(f"exact:  {1000 * single:7.2f} ms/query one at a time, {1000 * batch:6.2f} ms/query in a batch of "
          f"{a.queries}; recall 1.000")

    import faiss

    flat = faiss.IndexFlatIP(a.dim)
    flat.add(g)
    for batch in (1, 20, 100):
        reps = max(1, 40 // batch)
        t0 = time.perf_counter()
        for _ in range(reps):
            _, found = flat.search(q[:batch], a.k)
        per = (time.perf_counter() - t0) / (reps * batch)
        recall = np.mean([len(set(f) & set(t)) / a.k for f, t in zip(found, truth[:batch])])
        print(f"faiss flat (exact): {1000 * per:7.2f} ms/query in batches of {batch:3d}; recall {recall:.3f}")
    del flat
    if a.hnsw_n < a.n:  # an HNSW graph of the whole gallery takes long on 2 cores: built on its first rows
        g = g[: a.hnsw_n]
        sel = np.flatnonzero(truth[:, 0] < a.hnsw_n)  # queries whose own tile is kept
        q = q[sel]
        _, truth = exact_top_k(q, g, None, a.k)
        a.queries = len(q)
        print(f"HNSW on the first {a.hnsw_n:,} vectors ({a.queries} of the queries):")
    t0 = time.perf_counter()
    index = build_hnsw(g)
    build = time.perf_counter() - t0
    print(f"HNSW (M {HNSW_M}, efConstruction {HNSW_EF_CONSTRUCTION}): built in {build:.0f} s, peak RSS {rss_mb():.0f} MB")
    for ef in (64, 128, 256, 512):
        index.hnsw.efSearch = ef
        t0 = time.perf_counter()
        found = np.concatenate([index.search(q[i:i + 1], a.k)[1] for i in range(a.queries)])
        single = (time.perf_counter() - t0) / a.queries
        recall = np.mean([len(set(f) & set(t)) / a.k for f, t in zip(found, truth)])
        print(f"  efSearch {ef:4d}: {1000 * single:6.2f} ms/query one at a time, recall@{a.k} {recall:.3f}")


if __name__ == "__main__":
    main()
