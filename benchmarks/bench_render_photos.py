"""Rendering full-size photos: `gtauav render --size 4000x2250 --style mild`, against another revision's code.

    python benchmarks/bench_render_photos.py [--baseline REV] [--photos 18] [--work DIR]

The real-flight bench's world (bench_real_flight.py: a 10,240 px orthophoto at 5 cm a pixel, flat ground) and its
survey line of nadir 4000 x 2250 photos (a Phantom 3's 16:9 frame), drawn as JPEGs with the mild domain gap on
render's default threads (one per core). For each revision, in a fresh process one after the other: the command's
wall time, the views per second after the mosaic is read (the progress bar's span: the command's seconds less
the texture's load, timed apart), and a digest of every JPEG's bytes, so that two revisions that write the same
files say so. Target (issue #40): 1 view/s on 2 cores. Run alone on idle cores.
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_real_flight import GSD, SIZE, flight, write_poses  # noqa: E402

LOAD = r"""
import sys, time
sys.path.insert(0, sys.argv[1])
from gtauav_build.synth.render import Texture
from gtauav_build.tiles.source import open_mosaic
t0 = time.perf_counter()
with open_mosaic(sys.argv[2]) as m:
    Texture.from_mosaic(m)
print(time.perf_counter() - t0)
"""


def measure(tree: Path, world: Path, poses: Path, out: Path) -> dict:
    """Wall time of `gtauav render` run from ``tree``'s code, its texture load, and the digest of what it wrote."""
    shutil.rmtree(out, ignore_errors=True)
    this_tree = f"import sys; sys.path.insert(0, {str(tree)!r}); from gtauav_build.cli.main import cli; cli()"
    cmd = [sys.executable, "-c", this_tree, "-q", "render", str(out), "--mosaic", str(world), "--poses", str(poses),
           "--style", "mild"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode:
        sys.exit(f"gtauav render failed on {tree}:\n{r.stderr[-3000:]}")
    load = float(subprocess.run([sys.executable, "-c", LOAD, str(tree), str(world)], capture_output=True, text=True,
                                check=True).stdout.strip())
    digest = hashlib.sha256()
    images = sorted((out / "drone" / "images").iterdir())
    for f in images:
        digest.update(f.read_bytes())
    return {"views": len(images), "wall": wall, "load": load, "digest": digest.hexdigest()[:16]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="a git revision to compare with")
    ap.add_argument("--photos", type=int, default=18)
    ap.add_argument("--work", type=Path, default=ROOT / "bench-flight")
    args = ap.parse_args()
    from gtauav_build.synth.mosaic import write_mosaic

    args.work.mkdir(parents=True, exist_ok=True)
    world = args.work / "world.tif"
    if not world.exists():
        write_mosaic(world, size=SIZE, gsd=GSD, seed=7)
    poses = write_poses(args.work / f"poses_render_{args.photos}.csv", flight(args.photos), flip=False)
    out = args.work / "render-bench"
    runs = {"this code": measure(ROOT, world, poses, out)}
    if args.baseline:
        old = args.work / "baseline-tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(old), args.baseline], check=True)
        try:
            runs[f"baseline {args.baseline}"] = measure(old, world, poses, out)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)])
    shutil.rmtree(out, ignore_errors=True)
    print(f"{args.photos} photos 4000x2250, style mild, JPEG, render's default threads (target 1 view/s)")
    for name, r in runs.items():
        rate = r["views"] / (r["wall"] - r["load"])
        print(f"  {name:<22} {r['views']} views in {r['wall']:5.1f} s ({r['load']:.1f} s of it the mosaic's load): "
              f"{r['views'] / r['wall']:.2f} views/s overall, {rate:.2f} after the load   files {r['digest']}")
    if len(runs) == 2:
        new, base = runs.values()
        same = "the same bytes" if new["digest"] == base["digest"] else "OTHER BYTES"
        print(f"  {base['wall'] / new['wall']:.2f}x the baseline's speed overall; {same}")


if __name__ == "__main__":
    main()
