"""Are two demo runs the same? Tables (metadata aside), summary figures, and every tile and view byte for byte.

For refactors that must not change a figure: run `gtauav demo --out A --quick` before and
`gtauav demo --out B --quick` after, then

    python benchmarks/compare_demo_runs.py A B

Timing columns (localized.parquet `seconds`) are reported, not compared.
"""

from __future__ import annotations

import argparse
import filecmp
import json
from pathlib import Path

import pyarrow.parquet as pq

TABLES = ["dataset/tiles.parquet", "dataset/queries.parquet", "dataset/pairs.parquet", "dataset/rejects.parquet",
          "localization/localized.parquet", "report-fine_tuned/per_query.parquet"]
TIMING = {"seconds"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args()
    same = True
    for t in TABLES:
        ta, tb = (pq.read_table(d / t).replace_schema_metadata(None) for d in (args.a, args.b))
        differ = [c for c in ta.column_names if c not in tb.column_names or not ta.column(c).equals(tb.column(c))]
        differ += [c for c in tb.column_names if c not in ta.column_names]
        same &= not (set(differ) - TIMING)
        print(f"{t}: {'identical' if not differ else 'differs in ' + ', '.join(differ)}")
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (args.a, args.b))
    for key in ("models", "localization", "dataset"):
        ok = {k: v for k, v in sa[key].items() if k not in ("report", "path")} == \
             {k: v for k, v in sb[key].items() if k not in ("report", "path")}
        same &= ok
        print(f"summary.json {key}: {'identical' if ok else 'DIFFERS'}")
    for folder in ("dataset/satellite", "dataset/drone/images"):
        files = sorted((args.a / folder).iterdir())
        ok = all(filecmp.cmp(p, args.b / folder / p.name, shallow=False) for p in files)
        same &= ok
        print(f"{folder}: {len(files)} files {'byte-identical' if ok else 'DIFFER'}")
    print("the runs are the same" if same else "the runs DIFFER")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
