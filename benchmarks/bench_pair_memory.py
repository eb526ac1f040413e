"""Peak memory and time of `gtauav pair` on a million poses (GTA-UAV's map and levels, as bench_pair.py).

    python benchmarks/bench_pair_memory.py [--poses 1000000] [--format parquet|csv] [--baseline REV]

Each run is a fresh process (its peak resident memory is the kernel's ru_maxrss of that child, from wait4), pairing the
same seeded poses with the default options on the 21,760-tile index of bench_pair.py. With --baseline, the
same is run on the code of a git revision (a temporary worktree of it), after ours, and the ratio printed.
Run alone on idle cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import json, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[1] + "/benchmarks")
from bench_pair import make_index
from gtauav_build.pairing.build import PairOptions, build_pairs
ds, poses = Path(sys.argv[2]), Path(sys.argv[3])
make_index(ds)
t0 = time.perf_counter()
s = build_pairs(ds, poses, PairOptions(), overwrite=True)
print(json.dumps({"seconds": time.perf_counter() - t0, "accepted": s.accepted,
                  "pairs": sum(s.pairs_by_label_zoom.values())}))
"""


def run(tree: Path, ds: Path, poses: Path) -> dict:
    """Pair in a child process on the code under ``tree``: its figures and its own peak RSS in GB (wait4)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tree), str(ds), str(poses)], stdout=out, stderr=err,
                                text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0), err.seek(0)
        if proc.returncode:
            sys.exit(f"pairing failed on {tree}:\n{err.read()[-3000:]}")
        return {**json.loads(out.read().strip().splitlines()[-1]), "peak_gb": usage.ru_maxrss / 1e6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=1_000_000)
    ap.add_argument("--format", choices=("parquet", "csv"), default="parquet", help="the pose file's format")
    ap.add_argument("--baseline", help="a git revision to compare with (e.g. HEAD~3)")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_pair import SIZE_M

    from gtauav_build.synth.poses import sample_poses, write_poses

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        poses = tmp / f"poses.{args.format}"
        write_poses(poses, sample_poses((0.0, 0.0, SIZE_M, SIZE_M), args.poses, seed=0))
        trees = [("this code", ROOT)]
        if args.baseline:
            old = tmp / "baseline"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(old), args.baseline],
                           check=True)
            trees.append((f"baseline {args.baseline}", old))
        results = {}
        try:
            for name, tree in trees:
                results[name] = r = run(tree, tmp / f"ds-{len(results)}", poses)
                print(f"{name}: {args.poses:,} poses ({args.format}), {r['accepted']:,} accepted, {r['pairs']:,} "
                      f"pairs: {r['seconds']:.1f} s ({r['seconds'] / args.poses * 1e6:.1f} s per million), peak "
                      f"{r['peak_gb']:.2f} GB (target: under 2 GB)", flush=True)
        finally:
            if args.baseline:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp / "baseline")])
        if len(results) == 2:
            new, base = results["this code"], results[f"baseline {args.baseline}"]
            print(f"peak memory {base['peak_gb'] / new['peak_gb']:.2f}x lower than the baseline's, time "
                  f"{base['seconds'] / new['seconds']:.2f}x its speed")


if __name__ == "__main__":
    main()
