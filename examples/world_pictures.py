"""The pictures of docs/synthetic.md: the second-generation world from above, under two suns, and 8 drone views.

    python examples/world_pictures.py [--out docs/img] [--seed 1]

Writes world2.jpg (the albedo, the true ortho under the satellite's sun, and the DSM's heights above the ground,
1 km each) and views2.jpg (8 views of 512 x 384 rendered in 3D on the DSM under other suns, 60-150 m up).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gtauav_build.geo.camera import intrinsics_from_fov  # noqa: E402
from gtauav_build.geo.terrain import open_dem  # noqa: E402
from gtauav_build.synth.ortho import write_true_ortho  # noqa: E402
from gtauav_build.synth.render import Texture, render_view  # noqa: E402
from gtauav_build.synth.sunlight import Sun  # noqa: E402
from gtauav_build.synth.world_files import write_world  # noqa: E402
from gtauav_build.tiles.source import open_mosaic  # noqa: E402


def read_rgb(path: Path) -> np.ndarray:
    import rasterio

    with rasterio.open(path) as src:
        return np.moveaxis(src.read([1, 2, 3]), 0, -1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/img"))
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        world, dsm, sat = tmp / "world.tif", tmp / "dsm.tif", tmp / "sat.tif"
        write_world(world, size=2048, gsd=0.5, seed=args.seed, dsm=dsm)
        write_true_ortho(world, dsm, sat, Sun(160.0, 50.0))
        with open_mosaic(world) as m:
            tex, b = Texture.from_mosaic(m), m.bounds
            crs = m.crs_wkt
        terrain = open_dem(dsm, crs, b)
        above = terrain.z - np.nanmin(terrain.z)
        heights = cv2.applyColorMap(np.clip(above * 255 / np.nanmax(above), 0, 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        small = [cv2.resize(a, (682, 682), interpolation=cv2.INTER_AREA)
                 for a in (read_rgb(world), read_rgb(sat), heights[..., ::-1][:2048, :2048])]
        cv2.imwrite(str(args.out / "world2.jpg"), np.concatenate(small, 1)[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 88])
        fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(60.0, 46.8, 512, 384))
        rng = np.random.default_rng(args.seed)
        views = []
        # seed 1's village (north-east and south-west), river, forest and fields first, then anywhere
        # (metres east, metres north of the south-west corner, pitch): seed 1's two villages, its river, a
        # forest's edge; then anywhere
        spots = [(900, 960, -80.0), (70, 110, -80.0), (300, 420, -60.0), (560, 560, -70.0)]
        while len(views) < 8:
            u, v, pitch = spots.pop(0) if spots else (*rng.uniform(150, 874, 2), rng.uniform(-90, -50))
            x, y = b[0] + u, b[1] + v
            pose = dict(x=x, y=y, alt=0.0, cam_z=float(terrain.height(x, y)) + rng.uniform(60, 150), roll=0.0,
                        pitch=pitch, yaw=rng.uniform(0, 360), fx=fx, fy=fy, cx=cx, cy=cy)
            try:
                views.append(render_view(tex, pose, 512, 384, terrain, Sun(rng.uniform(0, 360), rng.uniform(25, 65))))
            except Exception:  # a view that leaves the map: draw another
                continue
        grid = np.concatenate([np.concatenate(views[i:i + 4], 1) for i in (0, 4)], 0)
        cv2.imwrite(str(args.out / "views2.jpg"), cv2.resize(grid, (1536, 576), interpolation=cv2.INTER_AREA)[..., ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(args.out / "world2.jpg")
    print(args.out / "views2.jpg")


if __name__ == "__main__":
    main()
