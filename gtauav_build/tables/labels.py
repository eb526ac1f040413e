"""The label rule, in one place: which IoU makes a pair positive or semi-positive, and which labels count.

A pair of IoU > pos is positive, pos >= IoU > semi semi-positive, anything else
no pair at all (GTA-UAV's thresholds: pos 0.39, semi 0.14). Training takes
`positive` or `positive+semipositive` pairs (--train-pairs), scoring counts the
same sets as correct retrievals (--positives).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UsageError

POSITIVE, SEMIPOSITIVE = "positive", "semipositive"
LABELS = (POSITIVE, SEMIPOSITIVE, "none")  # Thresholds.codes' order
LABEL_SETS = {"positive": frozenset({POSITIVE}), "positive+semipositive": frozenset({POSITIVE, SEMIPOSITIVE})}


@dataclass(frozen=True)
class Thresholds:
    """pos and semi: the IoU a pair must pass to be positive, semi-positive."""
    pos: float = 0.39
    semi: float = 0.14

    def check(self) -> None:
        """A UsageError naming --semi and --pos unless 0 <= semi < pos <= 1."""
        if not 0.0 <= self.semi < self.pos <= 1.0:
            raise UsageError(f"--semi {self.semi} and --pos {self.pos}: need 0 <= semi < pos <= 1")

    def label(self, iou) -> np.ndarray:
        """Each IoU's label: positive, semipositive, or none (not a pair)."""
        return np.asarray(LABELS)[self.codes(iou)]

    def codes(self, iou) -> np.ndarray:
        """Each IoU's label as its index in LABELS (int8): one byte a pair, for tables of millions of pairs."""
        iou = np.asarray(iou)
        return np.where(iou > self.pos, 0, np.where(iou > self.semi, 1, 2)).astype(np.int8)  # LABELS' order

    def describe(self) -> dict:
        """The rule as dataset.json's pairing.thresholds records it."""
        return {POSITIVE: f"iou > {self.pos}", SEMIPOSITIVE: f"{self.semi} < iou <= {self.pos}"}


def label_set(name: str, option: str) -> frozenset:
    """The labels a --train-pairs / --positives value stands for; a UsageError naming ``option`` otherwise."""
    if name not in LABEL_SETS:
        raise UsageError(f"{option} {name!r}: choose {' or '.join(LABEL_SETS)}")
    return LABEL_SETS[name]
