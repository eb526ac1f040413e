"""Rendering speed on the second world's DSM and DEM, lit and unlit, against another revision's code.

    python benchmarks/bench_render_terrain.py [--baseline REV] [--views 20] [--size 512x384]

The second-generation world (seed 1, 2048 px at 0.5 m: houses and trees in its DSM, 60 m of hills in its DEM),
20 views 150 m up, 0-30 degrees off nadir, as bench_terrain.py draws them. For each revision, in a fresh process:
views per second on 1 thread (best of 3 passes) and on 2 threads (render's --workers 2 threads), without and with
a sun (azimuth 135, elevation 45: shading and shadows), and a digest of every view's bytes, so that two
revisions that draw the same pixels say so. Run alone on idle cores; the two revisions run one after the other.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import hashlib, json, sys, time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import numpy as np
from pyproj import CRS
from gtauav_build.geo.camera import intrinsics_from_fov
from gtauav_build.geo.terrain import open_dem
from gtauav_build.synth.render import Texture, render_view
from gtauav_build.synth.sunlight import Sun
from gtauav_build.tiles.source import open_mosaic
world, n, (W, H) = Path(sys.argv[2]), int(sys.argv[3]), (int(v) for v in sys.argv[4].split("x"))
with open_mosaic(world / "world.tif") as m:
    tex, bounds = Texture.from_mosaic(m), m.bounds
out = {}
for surface in ("dsm", "dem"):
    terrain = open_dem(world / f"{surface}.tif", CRS("EPSG:32633").to_wkt(), bounds)
    fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(60.0, 46.8, W, H))
    rng = np.random.default_rng(0)
    poses = []
    for _ in range(n):
        x, y = (bounds[0] + bounds[2]) / 2 + rng.uniform(-150, 150), (bounds[1] + bounds[3]) / 2 + rng.uniform(-150, 150)
        poses.append(dict(x=x, y=y, alt=150.0, cam_z=float(terrain.height(x, y)) + 150.0, roll=0.0,
                          pitch=rng.uniform(-90, -60), yaw=rng.uniform(-180, 180), fx=fx, fy=fy, cx=cx, cy=cy))
    for lit, sun in (("unlit", None), ("lit", Sun(135.0, 45.0))):
        digest = hashlib.sha256()
        for p in poses:
            digest.update(render_view(tex, p, W, H, terrain, sun).tobytes())
        best = {}
        for workers in (1, 2):
            for _ in range(3 if workers == 1 else 2):
                with ThreadPoolExecutor(workers) as pool:
                    t0 = time.perf_counter()
                    list(pool.map(lambda p: render_view(tex, p, W, H, terrain, sun), poses))
                    best[workers] = max(best.get(workers, 0.0), n / (time.perf_counter() - t0))
        out[f"{surface} {lit}"] = {"1": best[1], "2": best[2], "digest": digest.hexdigest()[:16]}
print(json.dumps(out))
"""


def measure(tree: Path, world: Path, n: int, size: str) -> dict:
    """The figures of the code under ``tree``, from a fresh process."""
    r = subprocess.run([sys.executable, "-c", CHILD, str(tree), str(world), str(n), size], capture_output=True,
                       text=True)
    if r.returncode:
        sys.exit(f"rendering failed on {tree}:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="a git revision to compare with")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", default="512x384", help="WIDTHxHEIGHT of the views")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from gtauav_build.synth.world_files import write_world

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_world(tmp / "world.tif", size=2048, gsd=0.5, seed=1, dsm=tmp / "dsm.tif", dem=tmp / "dem.tif")
        runs = {"this code": measure(ROOT, tmp, args.views, args.size)}
        if args.baseline:
            old = tmp / "baseline"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(old), args.baseline],
                           check=True)
            try:
                runs[f"baseline {args.baseline}"] = measure(old, tmp, args.views, args.size)
            finally:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)])
    print(f"{args.views} views {args.size}, the second world (views/s; best of 3 passes on 1 thread, of 2 on 2)")
    for name, r in runs.items():
        for case, f in r.items():
            print(f"  {name:<22} {case:<10} 1 thread {f['1']:5.1f}   2 threads {f['2']:5.1f} (target 20)   "
                  f"pixels {f['digest']}")
    if len(runs) == 2:
        new, base = runs.values()
        for case in new:
            same = "the same bytes" if new[case]["digest"] == base[case]["digest"] else "OTHER BYTES"
            print(f"  {case:<10} {new[case]['2'] / base[case]['2']:.2f}x the baseline on 2 threads, "
                  f"{new[case]['1'] / base[case]['1']:.2f}x on 1; {same}")


if __name__ == "__main__":
    main()
