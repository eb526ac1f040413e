"""`gtauav validate` against `gtauav pair` on one large dataset: wall time and peak memory of each.

    python benchmarks/bench_validate.py [--poses 1000000]

The dataset is bench_pair.py's GTA-UAV-sized tile index (24576 px at 0.45 m, zooms 4-7,
21,760 tiles; no pixels) paired with --poses seeded poses in the paper's ranges. Each
command runs in a fresh process, so its peak resident memory (ru_maxrss) is its own.
validate runs with --no-decode (there are no pixels to decode): files, geometry, labels
and splits, over every row. Printed: seconds and peak GB of each, and validate / pair.
Run it alone on idle cores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_pair import SIZE_M, make_index  # noqa: E402

from gtauav_build.synth.poses import PoseRanges, sample_poses, write_poses  # noqa: E402

MEASURE = """
import resource, sys, time
from gtauav_build.cli.main import cli
t0 = time.perf_counter()
try:
    cli(sys.argv[1:], standalone_mode=False)
except SystemExit:
    pass
print({"seconds": time.perf_counter() - t0, "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6})
"""


def run(*args) -> dict:
    out = subprocess.run([sys.executable, "-c", MEASURE, *map(str, args)], capture_output=True, text=True, cwd=ROOT)
    last = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
    if not last.startswith("{"):
        raise SystemExit(f"{args[0]} failed:\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}")
    return eval(last)  # noqa: S307 (our own printed dict)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ds, poses = Path(tmp) / "ds", Path(tmp) / "poses.csv"
        make_index(ds)
        t0 = time.perf_counter()
        write_poses(poses, sample_poses((0.0, 0.0, SIZE_M, SIZE_M), args.poses, seed=args.seed,
                                            ranges=PoseRanges(alt=(80, 650))))
        print(f"{args.poses:,} poses written in {time.perf_counter() - t0:.1f} s")
        pair = run("-q", "pair", ds, "--poses", poses)
        validate = run("-q", "validate", ds, "--no-decode")
        findings = json.loads((ds / "validation.json").read_text())["counts"]
        print(f"pair:     {pair['seconds']:6.1f} s, peak {pair['peak_gb']:.2f} GB")
        print(f"validate: {validate['seconds']:6.1f} s, peak {validate['peak_gb']:.2f} GB  (findings {findings})")
        print(f"validate / pair: time {validate['seconds'] / pair['seconds']:.2f}x, "
              f"memory {validate['peak_gb'] / pair['peak_gb']:.2f}x (target: under 2x each)")


if __name__ == "__main__":
    main()
