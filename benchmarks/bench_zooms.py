"""`gtauav tile --zooms auto --poses P`: which levels it picks, and how many poses then get a positive.

    python benchmarks/bench_zooms.py [--poses 2000] [--seed 0]

Two maps, poses drawn with seeded random positions (footprints wholly on the map) and
headings all round:
- GTA-UAV-sized: 24,576 px at 0.45 m (11 km), 512 x 384 views, 60 degree hfov, nadir to
  20 degrees off, 80-650 m up (GTA-UAV's altitudes);
- a small orthophoto: 600 px at 0.5 m (300 m), a Phantom 3's 4000 x 2250 photos (81.7
  degree hfov) at 40-60 m, nadir.
For each number of grids (offsets 0, T/k, 2T/k, ...) it prints the levels auto picks, the
share of poses with a positive (IoU > 0.39) and, against an ideal tile placed over each
footprint's centre at the best level, the share that any tile could serve. The counts come
from the same exact IoU `gtauav pair` computes, over every cell of every grid (a mosaic
with no empty pixels writes every one of them).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import shapely  # noqa: E402

from gtauav_build.geo.camera import intrinsics_from_fov  # noqa: E402
from gtauav_build.geo.footprint import footprints  # noqa: E402
from gtauav_build.pairing.iou import polygon_area  # noqa: E402
from gtauav_build.pairing.zoom_choice import _greedy, positives_by_level  # noqa: E402
from gtauav_build.tiles.grid import TileGrid  # noqa: E402


def sample(grid: TileGrid, n, alt, size, hfov, tilt, rng):
    w, h = size
    vfov = math.degrees(2 * math.atan(math.tan(math.radians(hfov / 2)) * h / w))
    fx, fy, cx, cy = (np.full(n, float(v)) for v in intrinsics_from_fov(hfov, vfov, w, h))
    minx, miny, maxx, maxy = grid.bounds
    span = maxx - minx
    x = rng.uniform(minx + 0.3 * span, maxx - 0.3 * span, n)
    y = rng.uniform(miny + 0.3 * span, maxy - 0.3 * span, n)
    fp = footprints(x, y, rng.uniform(*alt, n), np.zeros(n), -90 + rng.uniform(0, tilt, n), rng.uniform(0, 360, n),
                    fx, fy, cx, cy, np.full(n, w), np.full(n, h), 1e6)
    c = fp.corners[fp.ok]
    return c, np.abs(polygon_area(c))


def ideal_share(grid, corners, areas, pos):
    """Share of footprints a tile centred on them reaches IoU > pos with, at some level."""
    good = 0
    for c, a in zip(corners, areas):
        p = shapely.Polygon(c)
        cx, cy = c.mean(axis=0)
        best = 0.0
        for z in range(25):
            s = grid.tile_span(z)
            if s * s < pos * a:
                break
            t = shapely.box(cx - s / 2, cy - s / 2, cx + s / 2, cy + s / 2)
            best = max(best, p.intersection(t).area / p.union(t).area)
        good += best > pos
    return good / len(areas)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    cases = [("GTA-UAV-sized, 24,576 px", TileGrid(0, 24576 * 0.45, 24576 * 0.45, 24576 * 0.45, 256),
              dict(alt=(80, 650), size=(512, 384), hfov=60.0, tilt=20.0)),
             ("small orthophoto, 600 px", TileGrid(0, 300, 300, 300, 256),
              dict(alt=(40, 60), size=(4000, 2250), hfov=81.7, tilt=0.0))]
    for name, grid, kw in cases:
        rng = np.random.default_rng(a.seed)
        corners, areas = sample(grid, a.poses, rng=rng, **kw)
        print(f"{name}: {len(areas)} poses, ideal placement serves {100 * ideal_share(grid, corners, areas, 0.39):.1f}%")
        for k in (1, 2, 4, 8):
            offsets = [i * 256 // k for i in range(k)]
            t0 = time.perf_counter()
            chosen, covered = _greedy(positives_by_level(corners, areas, grid, offsets, 0.39), len(areas))
            print(f"  {k} grid(s) {str(offsets):<26} levels {min(chosen)}-{max(chosen)}: "
                  f"{100 * covered.mean():5.1f}% of poses get a positive ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
