"""More queries of the demo's world: N drone views with their own poses, suns and style, all in the test split.

    gtauav demo --quick --out Q --epochs 1                  # a demo's world and dataset (Q/dataset)
    python benchmarks/holdout_views.py Q/dataset --views 1000    # prints Q/holdout-1000/dataset

The quick demo's test split is about 105 scored queries, where one query is a point of R@1 and two runs that
differ only in their seed part by several points; `gtauav bench ablation --holdout` and
benchmarks/bench_precision.py --holdout score every run on the held-out views too. Built once (a rerun
prints the same folder); the views are drawn with pipeline/holdout.py's HOLDOUT_SEED, the world is the demo's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path, help="the demo's dataset (DEMO/dataset)")
    ap.add_argument("--views", type=int, default=1000, help="views to render (default 1000)")
    args = ap.parse_args()
    from gtauav_build.log import configure
    from gtauav_build.pipeline.holdout import holdout_views

    configure(0)
    print(holdout_views(args.dataset, args.views))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
