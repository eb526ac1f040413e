"""`gtauav tile --zooms auto --poses P`: levels from the footprints, checked by hand and by pairing.

Hand-worked: a nadir camera with a 90 degree field of view both ways sees a
2h x 2h square. On a 1024 m mosaic a level-z tile spans 1024 / 2^z m, so a
128 m footprint is exactly a level-3 tile and a 64 m one a level-4 tile; the
levels either side are 4x the area or a quarter of it (IoU <= 0.25 < 0.39).
"""

from __future__ import annotations

import math

import numpy as np
import pyarrow.parquet as pq

from .conftest import invoke, smooth_rgb, write_geotiff

X0, Y0 = 1000.0, 5000.0  # write_geotiff's north-west corner


def _poses(path, rows):
    cols = ["image", "x", "y", "alt", "roll", "pitch", "yaw", "hfov", "vfov", "width", "height"]
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for r in rows:
            f.write(",".join(str(r[c]) for c in cols) + "\n")
    return path


def _pose(i, x, y, alt, yaw=0.0, hfov=90.0, vfov=90.0, w=400, h=400):
    return dict(image=f"{i:03d}.png", x=x, y=y, alt=alt, roll=0.0, pitch=-90.0, yaw=yaw, hfov=hfov, vfov=vfov,
                width=w, height=h)


def test_levels_by_hand_and_every_pose_gets_a_positive(tmp_path):
    mosaic = write_geotiff(tmp_path / "m.tif", smooth_rgb(1024, 1024, 1))
    # tile-centred squares of 128 m and 64 m (IoU 1 at levels 3 and 4), one square off the map
    rows = [_pose(0, X0 + 192, Y0 - 320, 64.0), _pose(1, X0 + 608, Y0 - 416, 64.0),
            _pose(2, X0 + 96, Y0 - 96, 32.0), _pose(3, X0 + 5000, Y0 - 96, 32.0)]
    ds = tmp_path / "ds"
    r = invoke("tile", mosaic, ds, "--zooms", "auto", "--poses", _poses(tmp_path / "p.csv", rows), "--offset", "0")
    assert r.exit_code == 0, r.output
    assert sorted(set(pq.read_table(ds / "tiles.parquet").column("zoom").to_pylist())) == [3, 4]
    assert "levels 3-4 for 3 poses on the map (1 off it" in r.output


def test_a_flight_of_full_size_photos_on_a_small_orthophoto(tmp_path):
    """A 300 m orthophoto and 40 nadir 4000 x 2250 photos at 40-60 m, headings all round: the levels
    auto picks (with its four grids) give a positive at 0.39 to the poses it says they do, as `gtauav pair`
    then finds: all but a few, which no grid shifted along the diagonal serves (docs/tiling.md)."""
    mosaic = write_geotiff(tmp_path / "m.tif", smooth_rgb(600, 600, 2), res=(0.5, 0.5))
    rng = np.random.default_rng(4)
    hfov = 81.7  # Phantom 3: 20 mm equivalent on the full width of its 4:3 sensor
    vfov = math.degrees(2 * math.atan(math.tan(math.radians(hfov / 2)) * 2250 / 4000))
    rows = [_pose(i, X0 + rng.uniform(90, 210), Y0 - rng.uniform(90, 210), rng.uniform(40, 60),
                  yaw=rng.uniform(-180, 180), hfov=hfov, vfov=vfov, w=4000, h=2250) for i in range(40)]
    poses = _poses(tmp_path / "p.csv", rows)
    ds = tmp_path / "ds"
    r = invoke("tile", mosaic, ds, "--zooms", "auto", "--poses", poses)
    assert r.exit_code == 0, r.output
    tiles = pq.read_table(ds / "tiles.parquet")
    assert sorted(set(tiles.column("offset").to_pylist())) == [0, 64, 128, 192]
    r = invoke("-q", "pair", ds, "--poses", poses)
    assert r.exit_code == 0, r.output
    q = pq.read_table(ds / "queries.parquet").to_pylist()
    assert len(q) == 40
    served = sum(x["n_positive"] > 0 for x in q)
    # the choice's own count of served poses is what pairing finds
    r2 = invoke("tile", mosaic, tmp_path / "again", "--zooms", "auto", "--poses", poses)
    unserved = 40 - served
    assert (f"{unserved} pose(s) get no positive" in r2.output) == (unserved > 0)
    assert served >= 36
    # explicit levels that serve nobody are named, with the better choice
    r = invoke("tile", mosaic, tmp_path / "bad", "--zooms", "0", "--poses", poses)
    assert r.exit_code == 0 and "0 of 40 poses get a positive" in r.output and "--zooms auto picks it" in r.output
    r = invoke("tile", mosaic, tmp_path / "none", "--zooms", "auto")
    assert r.exit_code == 2 and "--poses" in r.output


def test_offsets_given_are_kept(tmp_path):
    mosaic = write_geotiff(tmp_path / "m.tif", smooth_rgb(1024, 1024, 1))
    rows = [_pose(0, X0 + 192, Y0 - 320, 64.0)]
    r = invoke("tile", mosaic, tmp_path / "ds", "--zooms", "auto", "--poses", _poses(tmp_path / "p.csv", rows),
               "--offset", "0", "--offset", "128")
    assert r.exit_code == 0, r.output
    t = pq.read_table(tmp_path / "ds" / "tiles.parquet")
    assert set(t.column("offset").to_pylist()) == {0, 128} and set(t.column("zoom").to_pylist()) == {3}
