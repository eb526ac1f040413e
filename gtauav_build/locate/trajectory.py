"""A track's positions and their 90% radii from its flow chain and its map fixes (`gtauav track`).

Between two map fixes the tracker carries the position by optical flow: ground-plane homographies
chained frame to frame, re-anchored at every accepted fix. A chain drifts, and over relief it drifts
by a bias rather than by noise: corners on roofs and tree tops move faster in the image than the
ground under them, so the chain overestimates the distance flown (by z / (h - z): 17% for 12 m trees
under a camera 80 m up), and the error grows with the distance flown, not with its square root.
So a stretch is re-solved as that bias makes it:

- **Corrections.** A fix accepted at frame b, the chain's prediction there p_b, the stretch's start a
  (the previous re-anchoring): the chain was off by c_b = F_b - p_b at b and by 0 at a, and every frame
  k between them is moved by c_b (s_k - s_a) / (s_b - s_a), s the distance flown along the chain.
  A fix accepted inside a stretch without re-anchoring it (one that needed the next keyframe to confirm
  it) is a knot of its own, c = F - chain there; after the last knot the correction holds.
- **Drift rate.** Each accepted fix with an accepted predecessor on the same chain, at least
  ``MIN_BASE`` metres of flight before it, is one observation of the flight's drift per metre flown,
  r = max(0, |c_b| - R_FIX) / (s_b - s_a). The rate used is their 90% quantile; with fewer than
  ``MIN_OBSERVED`` of them, the largest of them and ``DRIFT_PRIOR``.
- **The 90% radius** (uncertainty_m): R_FIX + rate * d, with d the distance flown to the nearest fix
  that bounds the frame (either side between two fixes; the one before after the last; the one after
  for frames carried back before the first). Frames the chain only predicted (no flow: the velocity
  held) count their distance ``PREDICTED_WEIGHT`` times.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

R_FIX = 3.0  # metres: the 90% radius of an accepted map fix (benchmarks/bench_track.py measures it)
DRIFT_PRIOR = 0.10  # metres of drift per metre flown on flow alone, until the flight shows its own
MIN_BASE = 20.0  # metres flown between two fixes for their disagreement to measure the drift rate
MIN_OBSERVED = 5  # observations of the drift rate before its 90% quantile alone is trusted
PREDICTED_WEIGHT = 3.0  # a frame placed by the held velocity (no flow) drifts this many times faster
QUANTILE = 0.9


@dataclass
class Chain:
    """What the tracker recorded, one entry per frame: the chain's position (after any re-anchoring there;
    NaN where nothing placed the frame), whether flow or only a prediction moved it, and the fixes."""

    raw: np.ndarray  # (n, 2) metres
    predicted: np.ndarray  # (n,) bool: moved by the held velocity, not by flow
    anchors: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> the chain's prediction before a re-anchoring
    knots: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> a fix accepted without re-anchoring
    first: int | None = None  # the first accepted fix (frames before it were carried back from it)

    def distance(self) -> np.ndarray:
        """s: the distance flown along the chain up to each frame (metres; predicted steps weighted)."""
        n = len(self.raw)
        step = np.zeros(n)
        for k in range(1, n):
            here = self.anchors.get(k, self.raw[k])
            d = float(np.hypot(*(here - self.raw[k - 1])))
            step[k] = 0.0 if not np.isfinite(d) else d * (PREDICTED_WEIGHT if self.predicted[k] else 1.0)
        return np.cumsum(step)


def corrections(chain: Chain, s: np.ndarray) -> np.ndarray:
    """(n, 2): how far each frame is moved (module docstring, Corrections). Frames before the first fix and
    stretches that ended without a prediction (the chain lost, or a restart) are not moved."""
    n = len(chain.raw)
    out = np.zeros((n, 2))
    if chain.first is None:
        return out
    edges = [chain.first] + sorted(k for k in chain.anchors if k > chain.first)
    for i, a in enumerate(edges):
        b = edges[i + 1] if i + 1 < len(edges) else n  # the stretch a..b-1; b re-anchors the chain
        xs, cs = [s[a]], [np.zeros(2)]
        for k in sorted(j for j in chain.knots if a < j < b):
            xs.append(s[k])
            cs.append(chain.knots[k] - chain.raw[k])
        if b < n and np.isfinite(chain.anchors[b]).all():
            xs.append(s[b])
            cs.append(chain.raw[b] - chain.anchors[b])
        xs, cs = np.array(xs), np.array(cs)
        for axis in range(2):  # np.interp holds the ends: after the last knot the correction stays
            out[a:b, axis] = np.interp(s[a:b], xs, cs[:, axis])
    return out


def _fixes(chain: Chain) -> list[int]:
    """Frames of every accepted fix, in order."""
    return sorted(set(chain.anchors) | set(chain.knots) | ({chain.first} if chain.first is not None else set()))


def _links_back(chain: Chain, k: int) -> bool:
    """Whether the fix at frame k corrected the stretch before it (or, the first, carried frames back)."""
    return k == chain.first or k in chain.knots or bool(np.isfinite(chain.anchors.get(k, np.nan)).all())


def drift_observations(chain: Chain, s: np.ndarray) -> list[float]:
    """The flight's drift rates, metres per metre flown (module docstring, Drift rate)."""
    fixes = _fixes(chain)
    rates = []
    for a, b in zip(fixes, fixes[1:]):
        before = chain.knots[a] - chain.raw[a] if a in chain.knots else np.zeros(2)  # a's own correction
        if b in chain.knots:  # confirmed inside a stretch: against the chain's own position there
            off = chain.knots[b] - chain.raw[b] - before
        elif b in chain.anchors and np.isfinite(chain.anchors[b]).all():
            off = chain.raw[b] - chain.anchors[b] - before
        else:
            continue
        if s[b] - s[a] >= MIN_BASE:
            rates.append(max(0.0, float(np.hypot(*off)) - R_FIX) / (s[b] - s[a]))
    return rates


def drift_rate(observed: list[float]) -> float:
    """The rate the 90% radii use: the observations' 90% quantile, or with few of them their largest and the
    prior's."""
    if len(observed) >= MIN_OBSERVED:
        return float(np.quantile(observed, QUANTILE))
    return max([DRIFT_PRIOR, *observed])


def radii(chain: Chain, s: np.ndarray, rate: float) -> np.ndarray:
    """The 90% radius of every frame (module docstring).

    Args:
        chain: the tracker's record.
        s: Chain.distance(): metres flown up to each frame.
        rate: drift_rate(): metres of drift per metre flown.

    Returns:
        (n,) metres; NaN where nothing placed the frame.
    """
    fixes = np.array(_fixes(chain), dtype=int)
    out = np.full(len(chain.raw), np.nan)
    if not len(fixes):
        return out  # nothing was ever fixed on the map: nothing is placed
    at = s[fixes]
    for k in np.flatnonzero(np.isfinite(chain.raw).all(axis=1)):
        j = int(np.searchsorted(fixes, k))  # fixes[j - 1] < k <= fixes[j]
        if j < len(fixes) and fixes[j] == k:
            out[k] = R_FIX
            continue
        before = s[k] - at[j - 1] if j > 0 else np.inf
        after = at[j] - s[k] if j < len(fixes) and _links_back(chain, int(fixes[j])) else np.inf
        out[k] = R_FIX + rate * min(before, after)
    return out
