"""Metre-level localization on the quick demo world: accuracy, the model choice, and time per query.

    python benchmarks/bench_localize.py                      # runs `gtauav demo --quick` first if needed
    python benchmarks/bench_localize.py --demo demo-run --ks 5,20,100

Prints, for the demo's fine-tuned checkpoint:
1. the matchers and transform models at K = 5 (how the defaults were chosen);
2. the defaults at several K: share localized, the error of queries whose top-1
   tile is a positive (median, within 10 m), refined and retrieval-only Dis@1;
3. time per query at K = 5 with the tile features cached: every query localized
   once to fill the cache, then again, timed, in one process (cv2 on one thread).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gtauav_build.dataset import Dataset  # noqa: E402
from gtauav_build.evaluate.run import EvalOptions, rank  # noqa: E402
from gtauav_build.log import configure  # noqa: E402
from gtauav_build.matching import run as L  # noqa: E402
from gtauav_build.matching.match import MatchOptions  # noqa: E402


def one(ds, ckpt, out, k, match, workers=None):
    opts = L.LocalizeOptions(top_k=k, match=match, workers=workers, ranking=EvalOptions(queries="with-positive"))
    return L.localize(ds, out, opts, checkpoint=ckpt, overwrite=True)


def line(label, r):
    t1 = r["top1_positive"]
    d = r["dis@1_m"]
    return (f"{label:<24} {100 * r['localized_share']:6.1f}%  {t1['refined']['median_m']:7.2f} m "
            f"{100 * t1['refined']['within_10m']:6.1f}%  {100 * (1 - r['refined_localized_only'].get('within_25m', 1)):5.1f}%"
            f"  {d['refined']:7.1f} m {d['retrieval']:7.1f} m {d['ratio']:5.2f}x  {r['seconds']['per_query_wall']:6.3f} s")


def warm_time(ds, ckpt, k, match):
    """Seconds per query with every needed tile's features already cached, one process."""
    import cv2

    cv2.setNumThreads(1)
    dataset = Dataset(ds)
    ranked = rank(dataset, EvalOptions(), checkpoint=ckpt, top_n=k)
    jobs = L._jobs(dataset, dataset.read("queries"), dataset.read("tiles"), ranked, k)
    L._init_worker(match, 100000, 1)
    det, cache = L._worker["detector"], L._worker["cache"]
    for j in jobs:
        L.localize_one(j, det, cache, "footprint")
    t0 = time.perf_counter()
    for j in jobs:
        L.localize_one(j, det, cache, "footprint")
    return (time.perf_counter() - t0) / len(jobs), len(jobs)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, default=ROOT / "demo-run-quick")
    ap.add_argument("--ks", default="5,20,50,100")
    ap.add_argument("--skip-choice", action="store_true", help="Skip the matcher / transform comparison.")
    a = ap.parse_args()
    configure(-1)
    ckpt, ds = a.demo / "run" / "last.pt", a.demo / "dataset"  # the model the demo scores
    if not ckpt.exists():
        print(f"no {ckpt}: running `gtauav demo --quick --out {a.demo}` first (about 3 min on 2 cores)", flush=True)
        subprocess.run([sys.executable, "-m", "gtauav_build.cli", "-q", "demo", "--quick", "--out", str(a.demo)], check=True)
    out = a.demo / "bench-localize"
    head = (f"{'setting':<24} {'local.':>7}  {'top-1 positive':>17}  {'>25m':>5}  {'Dis@1 refined / retrieval / ratio':>33}"
            f"  {'s/query':>7}")
    sub = f"{'':<24} {'':>7}  {'median':>9} {'<=10m':>7}  {'(loc.)':>5}"
    base = MatchOptions()
    if not a.skip_choice:
        print("1. models at K = 5 (defaults: sift, homography)\n" + head + "\n" + sub)
        for label, m in (("sift + homography", base), ("sift + affine", replace(base, transform="affine")),
                         ("sift + similarity", replace(base, transform="similarity")),
                         ("orb + homography", replace(base, matcher="orb")),
                         ("sift, no CLAHE", replace(base, equalize=False)),
                         ("sift, contrast 0.04", replace(base, contrast=0.04))):
            print(line(label, one(ds, ckpt, out, 5, m)), flush=True)
    print("\n2. defaults by K\n" + head + "\n" + sub)
    for k in (int(x) for x in a.ks.split(",")):
        print(line(f"K = {k}", one(ds, ckpt, out, k, base)), flush=True)
    s, n = warm_time(ds, ckpt, 5, base)
    print(f"\n3. K = 5, tile features cached, one process: {s:.4f} s per query ({n} queries)")


if __name__ == "__main__":
    main()
