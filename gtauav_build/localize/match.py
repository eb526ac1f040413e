"""Feature matching of a drone view against one satellite tile (OpenCV).

A match is local features (SIFT, ORB or AKAZE), Lowe's ratio test and a
robust fit of the drone-pixel -> tile-pixel transform (MAGSAC++ for a
homography, RANSAC for the affine and similarity models). What a match is
worth as a position is decided by localize/estimate.py.

Scale: SIFT follows a scale change of a few octaves at best, and a photo at
full camera resolution can be 10x finer on the ground than a tile (1.7 cm
against 21 cm a pixel). So a drone photo is matched at the tile's scale: a
:class:`DroneView` shrinks it until one of its pixels covers at most
``scale_margin`` (1) tile pixels, for each tile's ground resolution, decoding a
big JPEG reduced (1/2, 1/4, 1/8 in the DCT) rather than at full size. The
fitted transform is returned in the photo's own pixels.

Pixel coordinates here are OpenCV's: the centre of pixel (0, 0) is (0, 0).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, UsageError
from ..tables.images import check_decodable, header_size, imread_flag, read_image

MATCHERS = ("sift", "orb", "akaze")
TRANSFORMS = ("homography", "affine", "similarity")


@dataclass(frozen=True)
class MatchOptions:
    """Feature matching settings: detector, Lowe ratio, transform, inliers needed, reprojection and scale tolerances."""
    matcher: str = "sift"
    transform: str = "homography"
    ratio: float = 0.8  # Lowe's ratio test: best / second-best descriptor distance
    min_inliers: int = 12
    reproj_px: float = 3.0  # robust-fit threshold, tile pixels
    max_features: int = 4000  # per image
    scale_tolerance: float = 2.0  # matched footprint area vs the pose's, either way (estimate.py)
    contrast: float = 0.01  # SIFT's contrast threshold (OpenCV's 0.04 finds too few keypoints in hazy views)
    equalize: bool = True  # CLAHE on both images before detection (evens out haze and exposure)
    # a drone pixel may be this many times finer on the ground than a tile pixel before the photo is shrunk
    # (1: matched at the tile's own resolution, measured best: benchmarks/bench_real_flight.py)
    scale_margin: float = 1.0

    def validate(self) -> None:
        """Refuse option values matching cannot use, with the flag named."""
        if self.matcher not in MATCHERS:
            raise UsageError(f"--matcher {self.matcher!r}: choose one of {', '.join(MATCHERS)}")
        if self.transform not in TRANSFORMS:
            raise UsageError(f"--transform {self.transform!r}: choose one of {', '.join(TRANSFORMS)}")
        if not 0 < self.ratio <= 1:
            raise UsageError(f"--ratio {self.ratio}: must lie in (0, 1]")
        if self.min_inliers < 4:
            raise UsageError(f"--min-inliers {self.min_inliers}: a transform needs at least 4 matches")
        if self.matcher == "akaze" and _akaze() is None:
            raise UsageError(f"--matcher akaze: this OpenCV ({cv2.__version__}) has no AKAZE (OpenCV 5 moved it out of "
                             "the main modules); use sift or orb, or install an OpenCV build that has it")
        if self.scale_tolerance <= 1:
            raise UsageError(f"--scale-tolerance {self.scale_tolerance}: must be above 1 (a factor either way)")
        if not self.scale_margin >= 1:
            raise UsageError(f"--scale-margin {self.scale_margin}: must be at least 1")


@dataclass
class Features:
    """Keypoints (pixel-edge coordinates) and their descriptors of one image."""
    points: np.ndarray  # (N, 2) float32, OpenCV pixel coordinates
    descriptors: np.ndarray | None  # (N, D); None when no keypoint was found
    shape: tuple[int, int]  # (height, width) of the image

    def __len__(self) -> int:
        return len(self.points)


class Detector:
    """One OpenCV feature detector with its descriptor matcher."""

    def __init__(self, opts: MatchOptions):
        self.opts = opts
        if opts.matcher == "sift":
            self._det = cv2.SIFT_create(nfeatures=opts.max_features, contrastThreshold=opts.contrast)
            norm = cv2.NORM_L2
        elif opts.matcher == "orb":
            # small tiles: a low FAST threshold and a small border keep enough keypoints
            self._det = cv2.ORB_create(nfeatures=opts.max_features, fastThreshold=7, edgeThreshold=15, patchSize=15)
            norm = cv2.NORM_HAMMING
        else:
            self._det = _akaze()(threshold=1e-4)
            norm = cv2.NORM_HAMMING
        self._bf = cv2.BFMatcher(norm)
        self._clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(4, 4)) if opts.equalize else None

    def detect(self, gray: np.ndarray) -> Features:
        """Keypoints and descriptors of a grey image (after CLAHE)."""
        if self._clahe is not None:
            gray = self._clahe.apply(gray)
        kp, desc = self._det.detectAndCompute(gray, None)
        pts = np.array([k.pt for k in kp], np.float32).reshape(-1, 2)
        return Features(pts, desc if len(kp) else None, gray.shape[:2])

    def ratio_matches(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (ia, ib) that pass the ratio test."""
        if a.descriptors is None or b.descriptors is None or len(a) < 2 or len(b) < 2:
            return np.empty(0, int), np.empty(0, int)
        knn = self._bf.knnMatch(a.descriptors, b.descriptors, k=2)
        ia, ib = [], []
        for pair in knn:
            if len(pair) == 2 and pair[0].distance < self.opts.ratio * pair[1].distance:
                ia.append(pair[0].queryIdx)
                ib.append(pair[0].trainIdx)
        return np.asarray(ia, int), np.asarray(ib, int)


def _akaze():
    """OpenCV's AKAZE constructor where this build has one (4.x main modules, or contrib), else None."""
    return getattr(cv2, "AKAZE_create", None) or getattr(getattr(cv2, "xfeatures2d", None), "AKAZE_create", None)


def read_gray(path: Path) -> np.ndarray | None:
    """The image as 8-bit grey, or None when it cannot be read (not a regular file, not an image, too big)."""
    try:
        return read_image(path, mode="gray")
    except InputError:
        return None


REDUCED_GRAY = {r: imread_flag("gray", r) for r in (8, 4, 2)}  # the largest reduction first


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the file's header (nothing decoded); None when it is not a readable image
    (:func:`~gtauav_build.tables.images.header_size` says why)."""
    try:
        return header_size(path)[:2]
    except InputError:
        return None


def read_gray_reduced(path: Path, size: tuple[int, int], scale: float) -> np.ndarray | None:
    """An image as 8-bit grey at ``scale`` of its size, decoded as little as it can be.

    Args:
        path: the image.
        size: its (w, h), from the header.
        scale: the wanted share of its size (<= 1).

    Returns:
        The grey image, area-resampled to the exact size after a decode reduced by the largest of 1/2, 1/4,
        1/8 that keeps it at least that big (a JPEG decodes reduced in the DCT, other formats whole); None
        when it does not decode.
    """
    w, h = size
    target = (max(1, round(w * scale)), max(1, round(h * scale)))
    r = next((r for r in REDUCED_GRAY if w / r >= target[0] and h / r >= target[1]), 1)
    try:
        check_decodable(path, size, header_size(path)[2], r)
    except InputError:
        return None
    gray = cv2.imread(str(path), imread_flag("gray", r))
    if gray is None:
        return None
    if (gray.shape[1], gray.shape[0]) != target:
        gray = cv2.resize(gray, target, interpolation=cv2.INTER_AREA)
    return gray


def file_to_scaled(file_size: tuple[int, int], scaled_shape: tuple[int, int]) -> np.ndarray:
    """3 x 3: OpenCV pixel coordinates of the file (``file_size`` (w, h)) -> those of its resized copy
    (``scaled_shape`` (h, w)); pixel edges map onto pixel edges."""
    kx, ky = scaled_shape[1] / file_size[0], scaled_shape[0] / file_size[1]
    return np.array([[kx, 0.0, 0.5 * kx - 0.5], [0.0, ky, 0.5 * ky - 0.5], [0.0, 0.0, 1.0]])


class DroneView:
    """One drone photo, matched at the ground resolution of each tile it meets.

    ``ground_px`` is the photo's ground sampling distance in metres per *file* pixel (None when the
    pose does not say). Features are computed once per scale step (quarter octaves) and kept.
    """

    def __init__(self, path: Path, detector: Detector, ground_px: float | None):
        self.path, self.detector, self.ground_px = Path(path), detector, ground_px
        self.size = image_size(self.path)  # (w, h); None when unreadable
        self.undecodable = False  # its header reads but its pixels do not decode
        self._features: dict[float, tuple[Features, np.ndarray]] = {}

    def scales(self, tile_ground_px: float, tile_shape: tuple[int, int]) -> list[float]:
        """Scales (photo pixels -> matching pixels, at most 1) to try against a tile of ``tile_ground_px``
        metres per pixel: one from the photo's ground resolution, else a small pyramid around the size
        at which the photo would cover as many pixels as the tile (a positive's footprint is about a tile)."""
        w, h = self.size
        margin = self.detector.opts.scale_margin
        if self.ground_px is not None and self.ground_px > 0:
            wanted = [margin * self.ground_px / tile_ground_px]
        else:
            k0 = margin * math.sqrt(tile_shape[0] * tile_shape[1] / (w * h))
            wanted = [k0, 2 * k0, 4 * k0]
        return sorted({_step(min(1.0, k)) for k in wanted}, reverse=True)

    def features(self, scale: float) -> tuple[Features, np.ndarray] | None:
        """Features of the photo at ``scale`` and the 3 x 3 from file pixels to the matched image's; None
        when the file cannot be decoded."""
        if scale not in self._features:
            gray = read_gray_reduced(self.path, self.size, scale)
            if gray is None:
                self.undecodable = True
                return None
            self._features[scale] = (self.detector.detect(gray), file_to_scaled(self.size, gray.shape[:2]))
        return self._features[scale]

    def most_features(self) -> int:
        """The most keypoints found at any scale tried so far (-1 before any)."""
        return max((len(f) for f, _ in self._features.values()), default=-1)


def _step(k: float) -> float:
    """``k`` rounded to quarter octaves (so tiles of one level share the photo's features), 1 kept exact."""
    return 1.0 if k >= 1.0 else float(2.0 ** (round(4 * math.log2(k)) / 4))


class FeatureCache:
    """Tile features computed once and kept for the ``capacity`` most recently used tiles."""

    def __init__(self, detector: Detector, capacity: int = 4096):
        self.detector, self.capacity = detector, capacity
        self._items: OrderedDict[str, Features | None] = OrderedDict()
        self.hits = self.misses = 0

    def get(self, path: Path) -> Features | None:
        """The features of a tile image (computed once, then from the cache); None when unreadable."""
        key = str(path)
        if key in self._items:
            self.hits += 1
            self._items.move_to_end(key)
            return self._items[key]
        self.misses += 1
        gray = read_gray(path)
        feats = None if gray is None else self.detector.detect(gray)
        self._items[key] = feats
        if len(self._items) > self.capacity:
            self._items.popitem(last=False)
        return feats


@dataclass
class Match:
    """A fitted drone-pixel -> tile-pixel transform, or why there is none."""

    matches: int  # correspondences after the ratio test
    inliers: int
    transform: np.ndarray | None  # 3 x 3
    src: np.ndarray  # (inliers, 2) drone pixels
    dst: np.ndarray  # (inliers, 2) tile pixels
    reason: str | None = None
    # every correspondence that passed the ratio test (inliers or not): PnP on relief (localize/pnp.py) picks its own
    all_src: np.ndarray | None = None
    all_dst: np.ndarray | None = None


def fit(detector: Detector, drone: Features, tile: Features) -> Match:
    """Match drone features to tile features and fit the transform.

    Args:
        detector: the matcher (its ratio test and fit settings).
        drone: the drone view's features.
        tile: the tile's features.

    Returns:
        Match: the transform and inliers, or the reason it failed.
    """
    opts = detector.opts
    empty = np.empty((0, 2), np.float32)
    if len(drone) < opts.min_inliers or len(tile) < opts.min_inliers:
        return Match(0, 0, None, empty, empty,
                     f"too few features to match (drone {len(drone)}, tile {len(tile)}): too little texture")
    ia, ib = detector.ratio_matches(drone, tile)
    if len(ia) < opts.min_inliers:
        return Match(len(ia), 0, None, empty, empty,
                     f"{len(ia)} matches pass the ratio test, fewer than --min-inliers {opts.min_inliers}")
    src, dst = drone.points[ia], tile.points[ib]
    if opts.transform == "homography":
        h, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, opts.reproj_px, maxIters=10000, confidence=0.9999)
    else:
        estimate = cv2.estimateAffine2D if opts.transform == "affine" else cv2.estimateAffinePartial2D
        a, mask = estimate(src, dst, method=cv2.RANSAC, ransacReprojThreshold=opts.reproj_px, maxIters=10000,
                           confidence=0.9999, refineIters=10)
        h = None if a is None else np.vstack([a, [0.0, 0.0, 1.0]])
    if h is None or mask is None:
        return Match(len(ia), 0, None, empty, empty, f"no {opts.transform} fits the {len(ia)} matches")
    keep = mask.ravel().astype(bool)
    n = int(keep.sum())
    if n < opts.min_inliers:
        return Match(len(ia), n, None, empty, empty, f"{n} inliers, fewer than --min-inliers {opts.min_inliers}")
    return Match(len(ia), n, h.astype(np.float64), src[keep], dst[keep], all_src=src, all_dst=dst)


def fit_view(view: DroneView, tile: Features, tile_ground_px: float) -> Match:
    """Fit a drone photo against a tile at the tile's scale.

    Args:
        view: the drone view (its features at the scales tried).
        tile: the tile's features.
        tile_ground_px: metres per tile pixel.

    Returns:
        The best Match of the scales tried; its transform and inliers in the photo's own pixels.
    """
    best = None
    for scale in view.scales(tile_ground_px, tile.shape):
        got = view.features(scale)
        if got is None:
            return Match(0, 0, None, np.empty((0, 2), np.float32), np.empty((0, 2), np.float32),
                         f"drone image {view.path} cannot be decoded")
        feats, to_scaled = got
        m = fit(view.detector, feats, tile)
        if m.transform is not None:
            back = np.linalg.inv(to_scaled)
            m.transform = m.transform @ to_scaled
            m.src = (np.c_[m.src, np.ones(len(m.src))] @ back.T)[:, :2].astype(np.float32)
            m.all_src = (np.c_[m.all_src, np.ones(len(m.all_src))] @ back.T)[:, :2].astype(np.float32)
        if best is None or (m.transform is not None, m.inliers) > (best.transform is not None, best.inliers):
            best = m
    return best
