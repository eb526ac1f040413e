"""A fix's evidence (matching/evidence.py): hand-worked cases, and a map with a look-alike place end to end.

The look-alike is made the way repetitive ground fools a matcher: a block of the map copied elsewhere, so a
view of it matches two places equally. Which tiles cover which copy is chosen here from the tile bounds.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import rasterio

from gtauav_build.geo.camera import Intrinsics, intrinsics_from_fov
from gtauav_build.geo.footprint import footprints
from gtauav_build.matching.estimate import QueryCamera
from gtauav_build.matching.evidence import MARGIN, Place, footprint_side, inlier_spread, weigh
from gtauav_build.matching.match import Detector, FeatureCache, Matching, MatchOptions
from gtauav_build.matching.run import Candidate, QueryJob, localize_one, localize_query
from gtauav_build.synth.mosaic import write_mosaic
from gtauav_build.synth.render import Texture, render_view
from gtauav_build.tiles.source import open_mosaic

from .conftest import invoke

W, H, HFOV, VFOV = 320, 240, 60.0, 46.8
ORIGIN = (500000.0, 4500000.0)  # write_mosaic's north-west corner
GSD = 0.5
BLOCK, SOURCE, COPY = 320, 60, 600  # pixels: a BLOCK-sided square at (SOURCE, SOURCE) copied to (COPY, COPY)


def test_spread_and_side_by_hand():
    square = np.array([[0, 0], [50, 0], [50, 25], [0, 25], [20, 10]], float)  # a 50 x 25 hull, one point inside
    assert inlier_spread(square, (100, 50)) == pytest.approx(0.25)
    assert inlier_spread(square[:2], (100, 50)) == 0.0  # two points span nothing
    g = np.diag([2.0, 2.0, 1.0])  # 2 m a pixel: a 10 x 10 image covers 20 x 20 m
    assert footprint_side(g, np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)) == pytest.approx(20.0)


def test_weighing_by_hand():
    fix = Place(0, (100.0, 100.0), 60)
    # side 100 m: agreement within max(10, 15) = 15 m
    same = Place(1, (110.0, 100.0), 20)  # 10 m off, another tile
    elsewhere = Place(2, (400.0, 100.0), 30)  # 300 m off, half the inliers: exactly the margin
    own_first_pass = Place(0, (130.0, 100.0), 50)  # the fix's own tile, 30 m off: not a rival
    ev = weigh(fix, 0.3, [fix, same, elsewhere, own_first_pass], 100.0, 11)
    assert (ev.agreeing, ev.rival_inliers, ev.rival_m, ev.confidence) == (1, 30, 300.0, "confirmed")
    ev = weigh(fix, 0.3, [fix, elsewhere, own_first_pass], 100.0, 11)
    assert ev.margin == pytest.approx(2.0) == MARGIN and ev.confidence == "distinct"
    ev = weigh(fix, 0.3, [fix, Place(2, (400.0, 100.0), 31)], 100.0, 11)
    assert ev.confidence is None and "ambiguous: 60 inliers, and 31 at a place 300 m away" in ev.reason
    ev = weigh(Place(0, (0.0, 0.0), 20), 0.3, [], 100.0, 11)  # no rival: the floor stands in for one
    assert ev.margin == pytest.approx(20 / 11) and ev.confidence is None
    ev = weigh(fix, 0.05, [fix, same], 100.0, 11)  # confirmed, but its inliers sit on 5% of the view
    assert ev.confidence is None and "cover 5% of the view" in ev.reason


@pytest.fixture(scope="module")
def lookalike(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lookalike")
    mosaic = write_mosaic(tmp / "world.tif", size=1024, gsd=GSD, seed=3)
    with rasterio.open(mosaic, "r+") as src:
        px = src.read()
        px[:, COPY:COPY + BLOCK, COPY:COPY + BLOCK] = px[:, SOURCE:SOURCE + BLOCK, SOURCE:SOURCE + BLOCK]
        src.write(px)
    ds = tmp / "ds"
    r = invoke("-q", "tile", mosaic, ds, "--zooms", "2", "--tile-size", "256", "--offset", "0", "--offset", "128")
    assert r.exit_code == 0, r.output
    with open_mosaic(mosaic) as m:
        tex = Texture.from_mosaic(m)
    fx, fy, cx, cy = (float(v) for v in intrinsics_from_fov(HFOV, VFOV, W, H))
    centre = ORIGIN[0] + (SOURCE + BLOCK / 2) * GSD, ORIGIN[1] - (SOURCE + BLOCK / 2) * GSD
    pose = dict(x=centre[0], y=centre[1], alt=110.0, roll=0.0, pitch=-90.0, yaw=20.0, fx=fx, fy=fy, cx=cx, cy=cy)
    view = tmp / "view.png"
    cv2.imwrite(str(view), cv2.cvtColor(render_view(tex, pose, W, H), cv2.COLOR_RGB2BGR))
    fp = footprints([pose["x"]], [pose["y"]], [110.0], [0.0], [-90.0], [20.0], Intrinsics(fx, fy, cx, cy, W, H), 1e6)
    c = fp.corners[0]
    area = 0.5 * abs(float(np.dot(c[:, 0], np.roll(c[:, 1], -1)) - np.dot(np.roll(c[:, 0], -1), c[:, 1])))
    cam = QueryCamera(W, H, fx, fy, cx, cy, 0.0, -90.0, 20.0, area, 110.0)
    shift = (COPY - SOURCE) * GSD
    tiles = pq.read_table(ds / "tiles.parquet").to_pylist()

    def nearest(x, y):
        t = min(tiles, key=lambda t: math.hypot(t["center_x"] - x, t["center_y"] - y))
        return Candidate(0, str(ds / t["path"]), (t["minx"], t["miny"], t["maxx"], t["maxy"]))

    return {"view": view, "cam": cam, "centre": centre, "true": nearest(*centre),
            "copy": nearest(centre[0] + shift, centre[1] - shift)}


def _localize(lookalike, candidates, trust=True):
    det = Detector(MatchOptions(matcher="sift"))
    cands = [Candidate(r + 1, c.path, c.bounds) for r, c in enumerate(candidates)]
    return localize_one(QueryJob(0, str(lookalike["view"]), lookalike["cam"], cands), det, FeatureCache(det),
                        "camera", trust=trust)


def test_a_look_alike_place_makes_a_fix_ambiguous_not_wrong(lookalike):
    alone = _localize(lookalike, [lookalike["true"]])  # one place matches: a fix, as before
    assert alone.localized and math.dist(alone.xy, lookalike["centre"]) < 2.0
    assert alone.evidence.confidence == "distinct" and alone.evidence.spread > 0.3
    both = _localize(lookalike, [lookalike["copy"], lookalike["true"]])  # the copy ranked first
    assert not both.localized and both.kind == "ambiguous match"
    assert "ambiguous" in both.reason and both.evidence.rival_m == pytest.approx((COPY - SOURCE) * GSD * 2 ** 0.5, abs=3)
    weighed = _localize(lookalike, [lookalike["copy"], lookalike["true"]], trust=False)  # the tracker's call
    assert weighed.localized and weighed.evidence.confidence is None


def test_auto_tries_each_matcher_in_turn(lookalike, tmp_path):
    matching = Matching(MatchOptions(matcher="auto"), threads=1)
    assert [(d.spec.name, d.opts.min_inliers) for d, _ in matching.stages] == [("xfeat", 35), ("sift", 12)]
    job = QueryJob(0, str(lookalike["view"]), lookalike["cam"], [lookalike["true"]])
    placed = localize_query(job, matching, "camera")
    assert placed.localized and math.dist(placed.xy, lookalike["centre"]) < 2.0
    (xfeat, xfeat_cache), _ = matching.stages
    first = localize_one(job, xfeat, xfeat_cache, "camera")
    assert placed.matcher == ("xfeat" if first.localized else "sift")  # sift only where xfeat placed nothing
    gone = Candidate(1, str(tmp_path / "no-such-tile.png"), lookalike["true"].bounds)
    refused = localize_query(QueryJob(0, str(lookalike["view"]), lookalike["cam"], [gone]), matching, "camera")
    assert not refused.localized and refused.matcher is None
    assert refused.reason.startswith("xfeat: no top-K tile matched") and " | sift: no top-K tile matched" in refused.reason
