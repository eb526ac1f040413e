"""Local features and their matching: two small protocols, and the OpenCV ones (torch-free).

An :class:`Extractor` turns an 8-bit grey image into keypoints, descriptors and
scores; a :class:`Matcher` turns two such sets into index pairs with scores (as
kornia and LightGlue separate a detector from a matcher). Which pair a
``--matcher`` name means: matching/registry.py; the learned ones: matching/learned.py.

Keypoints are in OpenCV pixel coordinates (the centre of pixel (0, 0) is (0, 0)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np


@dataclass
class Features:
    """Keypoints, their descriptors and scores, of one image."""
    points: np.ndarray  # (N, 2) float32, OpenCV pixel coordinates
    descriptors: np.ndarray | None  # (N, D); None when no keypoint was found
    shape: tuple[int, int]  # (height, width) of the image
    scores: np.ndarray | None = None  # (N,) detection scores, where the extractor gives them

    def __len__(self) -> int:
        return len(self.points)


class Extractor(Protocol):
    """Image -> Features. ``min_side``: the smallest image side (pixels) it can take."""
    name: str
    min_side: int
    rotation_invariant: bool  # its descriptors do not change when the image turns

    def extract(self, gray: np.ndarray) -> Features:
        """Features of an 8-bit grey image."""


class Matcher(Protocol):
    """Two feature sets -> index pairs (ia, ib) into them and a score per pair (higher is better)."""

    def match(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index pairs and scores."""


def akaze_constructor():
    """OpenCV's AKAZE constructor where this build has one (4.x main modules, or contrib), else None."""
    return getattr(cv2, "AKAZE_create", None) or getattr(getattr(cv2, "xfeatures2d", None), "AKAZE_create", None)


class OpenCVExtractor:
    """SIFT, ORB or AKAZE, after CLAHE when ``equalize`` (evens out haze and exposure)."""

    min_side = 8
    rotation_invariant = True

    def __init__(self, name: str, max_features: int, contrast: float, equalize: bool):
        self.name = name
        if name == "sift":
            self._det = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=contrast)
        elif name == "orb":
            # small tiles: a low FAST threshold and a small border keep enough keypoints
            self._det = cv2.ORB_create(nfeatures=max_features, fastThreshold=7, edgeThreshold=15, patchSize=15)
        else:
            self._det = akaze_constructor()(threshold=1e-4)
        self.norm = cv2.NORM_L2 if name == "sift" else cv2.NORM_HAMMING
        self._clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(4, 4)) if equalize else None

    def extract(self, gray: np.ndarray) -> Features:
        """Keypoints and descriptors of a grey image."""
        if self._clahe is not None:
            gray = self._clahe.apply(gray)
        kp, desc = self._det.detectAndCompute(gray, None)
        pts = np.array([k.pt for k in kp], np.float32).reshape(-1, 2)
        return Features(pts, desc if len(kp) else None, gray.shape[:2], np.array([k.response for k in kp], np.float32))


class RatioMatcher:
    """Brute-force nearest neighbours with Lowe's ratio test (best / second-best distance below ``ratio``)."""

    def __init__(self, norm: int, ratio: float):
        self._bf, self.ratio = cv2.BFMatcher(norm), ratio

    def match(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index pairs that pass the ratio test; the score is 1 - the ratio."""
        if a.descriptors is None or b.descriptors is None or len(a) < 2 or len(b) < 2:
            return np.empty(0, int), np.empty(0, int), np.empty(0, np.float32)
        ia, ib, score = [], [], []
        for pair in self._bf.knnMatch(a.descriptors, b.descriptors, k=2):
            if len(pair) == 2 and pair[0].distance < self.ratio * pair[1].distance:
                ia.append(pair[0].queryIdx)
                ib.append(pair[0].trainIdx)
                score.append(1.0 - pair[0].distance / max(pair[1].distance, 1e-9))
        return np.asarray(ia, int), np.asarray(ib, int), np.asarray(score, np.float32)


def mutual_nearest(a: np.ndarray, b: np.ndarray, min_similarity: float,
                   ratio: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of unit descriptors ``a`` (N, D) and ``b`` (M, D) by cosine similarity.

    Args:
        a, b: unit descriptors.
        min_similarity: a pair's cosine similarity must exceed it.
        ratio: Lowe's test on the descriptor distances sqrt(2 - 2 s): a's best in b must be closer than ``ratio``
            times its second best (1: no test). It drops the pairs a repeated pattern makes ambiguous.

    Returns:
        (ia, ib, similarity): the pairs each of which is the other's best and that pass both tests.
    """
    if not len(a) or not len(b):
        return np.empty(0, int), np.empty(0, int), np.empty(0, np.float32)
    from .argmax import column_argmax  # numba, loaded only by the matchers that need it (65 MB a process)

    sim = a @ b.T
    best_b = sim.argmax(axis=1)
    best_a = column_argmax(sim)
    ia = np.flatnonzero(best_a[best_b] == np.arange(len(a)))
    ib = best_b[ia]
    s = sim[ia, ib]
    keep = s > min_similarity
    if ratio < 1.0 and sim.shape[1] > 1:
        second = np.partition(sim[ia], sim.shape[1] - 2, axis=1)[:, -2]
        d1, d2 = np.sqrt(np.maximum(2 - 2 * s, 0)), np.sqrt(np.maximum(2 - 2 * second, 0))
        keep &= d1 < ratio * d2
    return ia[keep], ib[keep], s[keep].astype(np.float32)


class MutualNearestMatcher:
    """Mutual nearest neighbours on cosine similarity (XFeat's own matcher; 0.82 its authors' threshold)."""

    def __init__(self, min_similarity: float = 0.82, ratio: float = 1.0):
        self.min_similarity, self.ratio = min_similarity, ratio

    def match(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mutual nearest pairs above the similarity threshold."""
        if a.descriptors is None or b.descriptors is None:
            return np.empty(0, int), np.empty(0, int), np.empty(0, np.float32)
        return mutual_nearest(a.descriptors, b.descriptors, self.min_similarity, self.ratio)
