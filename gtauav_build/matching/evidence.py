"""How sure a fix is: whether another place matched almost as well, whether a second tile agrees, and how
much of the view its inliers cover.

A learned matcher finds 25-40 consistent "inliers" between a low view over a village and a look-alike block
of houses hundreds of metres away (walls, leaning roofs and cast shadows under another sun leave the true
place no better): six such fixes of 40 frames, 110-614 m off (docs/localization.md "Fixes that do not lie",
on benchmarks/bench_fixes.py's village). The inlier count alone cannot tell them from a weak true fix, so a fix
must also be

- **spread**: its inliers cover at least ``SPREAD_MIN`` of the view (the wrong fixes' covered
  3-14% of it, on one roof or one row of trees; true ones 13-64%);
- **confirmed** by a second candidate tile (another zoom or offset over the same ground) whose own match puts
  the view within ``agree_m`` of it, or **distinct**: at least ``MARGIN`` times the inliers of the best match
  that puts the view anywhere else (Lowe's ratio test, on places instead of descriptors: the wrong fixes
  beat their rival by 1.0-1.9x; the one at 2.4x covered 6% of the view).

``confidence`` is the label the fix passed by ("confirmed" or "distinct"); localize's metrics.json counts each
label's fixes more than 20 m off, and benchmarks/bench_fixes.py the placed ones per matcher.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .estimate import apply

SPREAD_MIN = 0.10  # the inliers' convex hull over the view's area
MARGIN = 2.0  # a fix no second tile confirms needs this many times the inliers of the best match elsewhere
AGREE_SHARE = 0.15  # two positions agree within this share of the footprint's side ...
AGREE_MIN_M = 10.0  # ... and at least this many metres


@dataclass(frozen=True)
class Place:
    """Where one candidate tile's match (first pass or refined) puts the view."""

    candidate: int  # index into the query's candidates
    xy: tuple[float, float]
    inliers: int


@dataclass
class Evidence:
    """What backs a fix, and the label it is trusted by (None: refused, ``reason`` says why)."""

    agreeing: int  # other candidate tiles whose match puts the view within agree_m of the fix
    rival_inliers: int  # the most inliers of a match that puts the view elsewhere (0: none did)
    rival_m: float | None  # how far that rival place lies from the fix
    margin: float  # the fix's inliers over max(rival_inliers, floor)
    spread: float  # its inliers' convex hull over the view's area
    confidence: str | None
    reason: str | None = None


def inlier_spread(src: np.ndarray, size: tuple[int, int]) -> float:
    """The share of a ``size`` (w, h) image the convex hull of the inlier points ``src`` (N, 2) covers."""
    if len(src) < 3:
        return 0.0
    hull = cv2.convexHull(np.asarray(src, np.float32).reshape(-1, 1, 2))
    return float(cv2.contourArea(hull)) / float(size[0] * size[1])


def footprint_side(g: np.ndarray, corners: np.ndarray) -> float:
    """The square root of the ground area the image outline ``corners`` covers through ``g`` (metres)."""
    ring, _ = apply(g, corners)
    x, y = ring[:, 0], ring[:, 1]
    return math.sqrt(abs(0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))))


def weigh(fix: Place, spread: float, places: list[Place], side_m: float, floor: int) -> Evidence:
    """The evidence for ``fix`` among every place the query's candidates matched.

    Args:
        fix: the chosen match's place.
        spread: its inliers' share of the view (inlier_spread).
        places: every candidate's matches (the fix's own included), first pass and refined.
        side_m: the footprint's side in metres (the agreement tolerance scales with it).
        floor: a rival no match reached counts as this many inliers (one fewer than a first-pass seed needs).

    Returns:
        The Evidence; ``confidence`` None when the fix is not to be trusted.
    """
    agree_m = max(AGREE_MIN_M, AGREE_SHARE * side_m)
    agreeing, rival, rival_m = set(), 0, None
    for p in places:
        d = math.hypot(p.xy[0] - fix.xy[0], p.xy[1] - fix.xy[1])
        if d <= agree_m:
            if p.candidate != fix.candidate:
                agreeing.add(p.candidate)
        elif p.inliers > rival and p.candidate != fix.candidate:  # its own tile's first pass often lies off
            rival, rival_m = p.inliers, d
    margin = fix.inliers / max(rival, floor, 1)
    ev = Evidence(len(agreeing), rival, rival_m, margin, spread, None)
    if spread < SPREAD_MIN:
        ev.reason = (f"its {fix.inliers} inliers cover {100 * spread:.0f}% of the view (under {100 * SPREAD_MIN:.0f}%): "
                     "one roof or row of trees matching a look-alike")
    elif ev.agreeing:
        ev.confidence = "confirmed"
    elif margin >= MARGIN:
        ev.confidence = "distinct"
    else:
        other = (f"{rival} at a place {rival_m:.0f} m away" if rival >= floor else
                 f"no other place matched, but one may have had up to {floor}")
        ev.reason = (f"ambiguous: {fix.inliers} inliers, and {other}; a fix needs {MARGIN:g}x the inliers of any other "
                     f"place, or a second tile agreeing within {agree_m:.0f} m")
    return ev


def evidence_columns(evidence: list[Evidence | None], localized: list[bool]) -> dict[str, list]:
    """The evidence columns of localized.parquet and locate's fixes (tables/reports.py EVIDENCE_COLUMNS), as lists:
    ``confidence`` only for a placed query, the rest for every weighed match, refused ones included (None where
    no match was weighed)."""
    def col(get):
        return [None if e is None else get(e) for e in evidence]

    return {"confidence": [e.confidence if e is not None and ok else None for e, ok in zip(evidence, localized)],
            "agreeing_tiles": col(lambda e: e.agreeing), "rival_inliers": col(lambda e: e.rival_inliers),
            "margin": col(lambda e: e.margin), "inlier_spread": col(lambda e: e.spread)}
