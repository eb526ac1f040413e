"""Rendering speed: 512 x 384 drone views from an 8192 px mosaic (prints views/s).

    python benchmarks/bench_render.py [--n 300]

Uses bench-out/mosaic-8192-seed0.tif (written by bench_tile.py, or here).
Poses in the paper's ranges (80-650 m). Timed: rendering and PNG writing of
all views with 2 threads, after the mosaic is loaded (load time printed apart).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=300)
    args = ap.parse_args()
    from gtauav_build.synth.mosaic import write_mosaic
    from gtauav_build.synth.poses import sample_poses, write_poses
    from gtauav_build.synth.render import Texture
    from gtauav_build.synth.render_run import RenderOptions, render_poses
    from gtauav_build.tiles.source import open_mosaic

    mosaic = ROOT / "bench-out" / "mosaic-8192-seed0.tif"
    if not mosaic.exists():
        mosaic.parent.mkdir(exist_ok=True)
        write_mosaic(mosaic, size=8192, gsd=0.45, seed=0)
    t0 = time.perf_counter()
    with open_mosaic(mosaic) as m:
        Texture.from_mosaic(m)
        bounds = m.bounds
    load = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        poses = Path(tmp) / "poses.csv"
        write_poses(poses, sample_poses(bounds, args.n, seed=0))
        r = render_poses(Path(tmp) / "ds", mosaic, poses, RenderOptions(style="mild", workers=2))
    render_s = r["seconds"] - load
    print(f"{r.rendered} views 512x384 from 8192 px: {render_s:.2f} s after a {load:.2f} s mosaic load "
          f"-> {r.rendered / render_s:.0f} views/s (style mild, PNG written)")


if __name__ == "__main__":
    main()
