"""Peak memory and time of `gtauav pair` on a million poses (GTA-UAV's map and levels, as bench_pair.py).

    python benchmarks/bench_pair_memory.py [--poses 1000000] [--format parquet|csv] [--baseline REV]
        [--pose-block ROWS]

Each run is a fresh process (its peak resident memory is its own high-water mark, VmHWM, read as it ends: wait4's
ru_maxrss would count the pages of the process that forked it), pairing the
same seeded poses with the default options on the 21,760-tile index of bench_pair.py. With --baseline, the
same is run on the code of a git revision (a temporary worktree of it), after ours, and the ratio printed, with
whether the three tables are the same bytes (sha256). --pose-block streams our code's pairing in two passes of that many
rows at a time, whatever the file's length (pairing.build.POSE_BLOCK; by default only files of more than
ONE_PASS rows are). Run alone on idle cores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import hashlib, json, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[1] + "/benchmarks")
from bench_pair import make_index
from gtauav_build.pairing import build
ds, poses = Path(sys.argv[2]), Path(sys.argv[3])
if sys.argv[4]:
    build.POSE_BLOCK = int(sys.argv[4])
    build.ONE_PASS = min(build.ONE_PASS, build.POSE_BLOCK)
make_index(ds)
t0 = time.perf_counter()
s = build.build_pairs(ds, poses, build.PairOptions(), overwrite=True)
seconds = time.perf_counter() - t0
digest = hashlib.sha256()
for name in ("queries", "pairs", "rejects"):
    with open(ds / f"{name}.parquet", "rb") as f:
        while chunk := f.read(1 << 24):
            digest.update(chunk)
hwm = [int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM")][0]
print(json.dumps({"seconds": seconds, "accepted": s.accepted, "pairs": sum(s.pairs_by_label_zoom.values()),
                  "sha256": digest.hexdigest()[:16], "stages": s.stage_seconds, "peak_gb": hwm / 1e6}))
"""


MAKE_POSES = """
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[1] + "/benchmarks")
from bench_pair import SIZE_M
from gtauav_build.synth.poses import sample_poses, write_poses
write_poses(Path(sys.argv[2]), sample_poses((0.0, 0.0, SIZE_M, SIZE_M), int(sys.argv[3]), seed=0))
"""  # in its own process: ten million poses are gigabytes, which the pairing processes must not inherit


def run(tree: Path, ds: Path, poses: Path, pose_block: int | None) -> dict:
    """Pair in a child process on the code under ``tree``: its figures and its own peak RSS in GB (VmHWM)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tree), str(ds), str(poses), str(pose_block or "")],
                                stdout=out, stderr=err, text=True)
        proc.wait()
        out.seek(0), err.seek(0)
        if proc.returncode:
            sys.exit(f"pairing failed on {tree}:\n{err.read()[-3000:]}")
        return json.loads(out.read().strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=1_000_000)
    ap.add_argument("--format", choices=("parquet", "csv"), default="parquet", help="the pose file's format")
    ap.add_argument("--baseline", help="a git revision to compare with (e.g. HEAD~3)")
    ap.add_argument("--pose-block", type=int, help="pose rows our code reads and pairs at a time (POSE_BLOCK)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        poses = tmp / f"poses.{args.format}"
        subprocess.run([sys.executable, "-c", MAKE_POSES, str(ROOT), str(poses), str(args.poses)], check=True)
        trees = [("this code", ROOT)]
        if args.baseline:
            old = tmp / "baseline"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(old), args.baseline],
                           check=True)
            trees.append((f"baseline {args.baseline}", old))
        results = {}
        try:
            for name, tree in trees:
                block = args.pose_block if tree == ROOT else None
                results[name] = r = run(tree, tmp / f"ds-{len(results)}", poses, block)
                stages = ", ".join(f"{k} {v:.1f} s" for k, v in r["stages"].items())
                print(f"{name}{f' (pose blocks of {block:,})' if block else ''}: {args.poses:,} poses ({args.format}), "
                      f"{r['accepted']:,} accepted, {r['pairs']:,} pairs: {r['seconds']:.1f} s "
                      f"({r['seconds'] / args.poses * 1e6:.1f} s per million), peak {r['peak_gb']:.2f} GB (target: "
                      f"under 2 GB); tables sha256 {r['sha256']}\n  {stages}", flush=True)
        finally:
            if args.baseline:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp / "baseline")])
        if len(results) == 2:
            new, base = results["this code"], results[f"baseline {args.baseline}"]
            same = "the same bytes" if new["sha256"] == base["sha256"] else "DIFFERENT bytes"
            print(f"peak memory {base['peak_gb'] / new['peak_gb']:.2f}x lower than the baseline's, time "
                  f"{base['seconds'] / new['seconds']:.2f}x its speed; tables: {same}")


if __name__ == "__main__":
    main()
