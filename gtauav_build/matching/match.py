"""Feature matching of a drone view against one satellite tile.

A match is local features and their matching (matching/features.py's registry:
OpenCV's SIFT, ORB or AKAZE with Lowe's ratio test, or a learned extractor and
matcher such as XFeat), and a robust fit of the drone-pixel -> tile-pixel transform (MAGSAC++ for a
homography, RANSAC for the affine and similarity models). What a match is
worth as a position is decided by matching/estimate.py.

Scale: SIFT follows a scale change of a few octaves at best, and a photo at
full camera resolution can be 10x finer on the ground than a tile (1.7 cm
against 21 cm a pixel). So a drone photo is matched at the tile's scale: a
:class:`DroneView` shrinks it until one of its pixels covers at most
``scale_margin`` (1) tile pixels, for each tile's ground resolution, decoding a
big JPEG reduced (1/2, 1/4, 1/8 in the DCT) rather than at full size. The
fitted transform is returned in the photo's own pixels.

A view whose pose gives its attitude and height is first warped onto the ground
at the tile's resolution, north up (matching/ground_view.py); the second pass
(:func:`rematch`) warps it by its first match into the tile's frame and matches
again. Both warps are composed into the transform.

Pixel coordinates here are OpenCV's: the centre of pixel (0, 0) is (0, 0).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, UsageError
from ..tables.images import check_decodable, header_size, imread_flag, read_image
from .estimate import QueryCamera, apply
from .features import Features, OpenCVExtractor, RatioMatcher, akaze_constructor
from .ground_view import ground_warp, refine_by_correlation, turn_about_centre, warp_view
from .registry import CASCADES, DEFAULT_MATCHER, MATCHERS, members, spec_of

TRANSFORMS = ("auto", "homography", "affine", "similarity")
LEARNED_FEATURES = 2048  # keypoints a learned extractor keeps per image (mutual nearest neighbours cost their product)
SEED_INLIERS = 12  # a first-pass match with this many inliers is refined by the second pass
UPSAMPLE = 1.5  # a warped view is drawn at most this many times finer than the photo's pixels on the ground


@dataclass(frozen=True)
class MatchOptions:
    """Feature matching settings: matcher, Lowe ratio, transform, inliers needed, tolerances, the view's warp."""
    matcher: str = DEFAULT_MATCHER  # a name of matching/registry.py
    # auto: a similarity on a view warped by the pose (the warp holds the perspective), else a homography
    transform: str = "auto"
    ratio: float | None = None  # Lowe's ratio test, best / second-best descriptor distance (None: the matcher's)
    min_inliers: int | None = None  # None: the matcher's own (matching/registry.py)
    reproj_px: float = 3.0  # robust-fit threshold, tile pixels
    max_features: int = 4000  # per image
    scale_tolerance: float = 2.0  # matched footprint area vs the pose's, either way (estimate.py)
    contrast: float = 0.01  # SIFT's contrast threshold (OpenCV's 0.04 finds too few keypoints in hazy views)
    equalize: bool = True  # CLAHE on both images before OpenCV's detectors (evens out haze and exposure)
    # a drone pixel may be this many times finer on the ground than a tile pixel before the photo is shrunk
    # (1: matched at the tile's own resolution, measured best: benchmarks/bench_real_flight.py)
    scale_margin: float = 1.0
    ground_warp: bool = True  # a query whose pose gives attitude and height is warped onto the ground first
    second_pass: bool = True  # warp by the first estimate and match again; kept when it gains inliers
    device: str | None = None  # torch device of the learned matchers (default: cuda when available)

    def __post_init__(self):
        for name in ("min_inliers", "ratio"):  # not given: the matcher's own (matching/registry.py)
            if getattr(self, name) is None and self.matcher in MATCHERS:
                object.__setattr__(self, name, getattr(MATCHERS[self.matcher], name))

    def validate(self) -> None:
        """Refuse option values matching cannot use, with the flag named (a cascade's: each member's)."""
        if self.matcher in CASCADES:
            for one in self.each():
                one.validate()
            return
        if spec_of(self.matcher).learned:
            from .learned import check_weights  # the packages' files, hashed

            check_weights(self.matcher)
        if self.transform not in TRANSFORMS:
            raise UsageError(f"--transform {self.transform!r}: choose one of {', '.join(TRANSFORMS)}")
        if not 0 < self.ratio <= 1:
            raise UsageError(f"--ratio {self.ratio}: must lie in (0, 1]")
        if self.min_inliers < 4:
            raise UsageError(f"--min-inliers {self.min_inliers}: a transform needs at least 4 matches")
        if self.matcher == "akaze" and akaze_constructor() is None:
            raise UsageError(f"--matcher akaze: this OpenCV ({cv2.__version__}) has no AKAZE (OpenCV 5 moved it out of "
                             "the main modules); use sift or orb, or install an OpenCV build that has it")
        if self.scale_tolerance <= 1:
            raise UsageError(f"--scale-tolerance {self.scale_tolerance}: must be above 1 (a factor either way)")
        if not self.scale_margin >= 1:
            raise UsageError(f"--scale-margin {self.scale_margin}: must be at least 1")


    def each(self) -> list["MatchOptions"]:
        """The options of each matcher ``matcher`` runs in turn (a cascade's members take their own --min-inliers and
        --ratio unless these were given)."""
        if self.matcher not in CASCADES:
            return [self]
        return [replace(self, matcher=name) for name in members(self.matcher)]


class Detector:
    """One ``--matcher``: its extractor and matcher (matching/features.py), built once per worker thread."""

    def __init__(self, opts: MatchOptions, threads: int | None = None):
        self.opts, self.spec = opts, spec_of(opts.matcher)
        if self.spec.learned:
            from .learned import build_learned  # torch: only for the learned matchers

            self.extractor, self.matcher = build_learned(self.spec.extractor, self.spec.matcher, self.spec.name,
                                                         opts.device, min(opts.max_features, LEARNED_FEATURES), threads,
                                                         opts.ratio)
        else:
            self.extractor = OpenCVExtractor(opts.matcher, opts.max_features, opts.contrast, opts.equalize)
            self.matcher = RatioMatcher(self.extractor.norm, opts.ratio)

    @property
    def seed_inliers(self) -> int:
        """Inliers a first-pass match needs to be refined by the second pass (whose result must then reach
        --min-inliers): a true match's first pass can be weak, the second pass makes it strong."""
        return min(SEED_INLIERS, self.opts.min_inliers) if self.opts.second_pass else self.opts.min_inliers

    @property
    def rotation_invariant(self) -> bool:
        """Whether its features survive the image turning (else a heading must be tried)."""
        return self.extractor.rotation_invariant

    def detect(self, gray: np.ndarray, inside: np.ndarray | None = None) -> Features:
        """Features of a grey image; with ``inside`` (a boolean mask), only the keypoints on it. An image smaller
        than the extractor takes gives no features."""
        if self.too_small(gray.shape):
            return Features(np.empty((0, 2), np.float32), None, gray.shape[:2])
        f = self.extractor.extract(gray)
        if inside is not None and len(f):
            c = np.clip(np.rint(f.points).astype(int), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
            keep = inside[c[:, 1], c[:, 0]]
            f = Features(f.points[keep], None if f.descriptors is None or not keep.any() else f.descriptors[keep],
                         f.shape, None if f.scores is None else f.scores[keep])
        return f

    def ratio_matches(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (ia, ib) the matcher accepts (the ratio test, mutual nearest neighbours or LightGlue)."""
        ia, ib, _ = self.matcher.match(a, b)
        return ia, ib

    def too_small(self, shape: tuple[int, int]) -> str | None:
        """Why an image of ``shape`` (h, w) cannot be matched, or None."""
        if min(shape[:2]) >= self.extractor.min_side:
            return None
        return (f"{shape[1]} x {shape[0]} px at the tile's scale, smaller than --matcher {self.opts.matcher} takes "
                f"({self.extractor.min_side} px a side)")


def read_gray(path: Path) -> np.ndarray | None:
    """The image as 8-bit grey, or None when it cannot be read (not a regular file, not an image, too big)."""
    try:
        return read_image(path, mode="gray")
    except InputError:
        return None


TILE_CACHE_BYTES = 256 << 20  # a worker's tile features; past it the least recently used go (SIFT: ~1 MB a tile)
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


@dataclass(frozen=True)
class Attempt:
    """One way of seeing the photo for a tile: decoded at ``scale``, then warped onto the ground at ``gsd`` metres
    a pixel with heading ``yaw`` (``gsd`` None: not warped, turned clockwise by ``turns`` quarter turns)."""
    scale: float
    gsd: float | None = None
    yaw: float | None = None
    turns: int = 0


class DroneView:
    """One drone photo, matched at the ground resolution of each tile it meets.

    ``ground_px`` is the photo's ground sampling distance in metres per *file* pixel (None when the
    pose does not say). With a ``camera`` that gives attitude and height (and ``ground_warp``), the photo is
    warped onto the ground at the tile's resolution, north up, before its features are extracted
    (matching/ground_view.py). Features are computed once per attempt and kept.
    """

    def __init__(self, path: Path, detector: Detector, ground_px: float | None, camera: QueryCamera | None = None):
        self.path, self.detector, self.ground_px = Path(path), detector, ground_px
        self.camera = camera if detector.opts.ground_warp else None
        self.size = image_size(self.path)  # (w, h); None when unreadable
        self.undecodable = False  # its header reads but its pixels do not decode
        self.small: str | None = None  # why an attempt's image was too small for the extractor
        self._gray: dict[float, np.ndarray] = {}
        self._features: dict[Attempt, tuple[Features, np.ndarray]] = {}
        self.warped: set[Attempt] = set()  # the attempts whose view the pose warped onto the ground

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

    def warpable(self) -> bool:
        """Whether the pose gives what the ground warp needs (attitude, height, intrinsics)."""
        cam = self.camera
        return cam is not None and bool(np.isfinite([cam.roll, cam.pitch, cam.alt]).all()) and cam.intrinsics() is not None

    def stages(self) -> int:
        """How many rounds of attempts there are: two when the pose's heading may be flipped (a learned matcher
        and a known heading: localize tries the flip when the pose's heading matched no tile, or only weakly),
        else one."""
        known = self.camera is not None and np.isfinite(self.camera.yaw)
        return 2 if self.warpable() and known and not self.detector.rotation_invariant else 1

    def attempts(self, tile_ground_px: float, tile_shape: tuple[int, int], stage: int = 0) -> list[Attempt]:
        """The views of the photo to match against a tile.

        Args:
            tile_ground_px: the tile's metres a pixel.
            tile_shape: its (h, w).
            stage: 0, or 1 for the flipped heading (DroneView.stages).

        Returns:
            Attempts: warped onto the ground with the pose's heading (stage 1: its flip) or, with no heading, four
            for features that do not turn with the image; unwarped, decoded at each scale (turned four ways for
            such features).
        """
        scales = self.scales(tile_ground_px, tile_shape)
        invariant = self.detector.rotation_invariant
        if self.warpable():
            cam = self.camera
            if np.isfinite(cam.yaw):
                yaws = [cam.yaw + 180.0 * stage]
            else:
                yaws = [0.0] if invariant else [0.0, 90.0, 180.0, 270.0]
            # at the tile's resolution, but never drawn more than UPSAMPLE times finer than the photo's own pixels
            fine = tile_ground_px if self.ground_px is None else max(tile_ground_px, self.ground_px / UPSAMPLE)
            return [Attempt(scales[0], _step(fine), y % 360.0) for y in yaws]
        turns = [0] if invariant else [0, 1, 2, 3]
        return [Attempt(s, turns=t) for s in scales for t in turns]

    def gray(self, scale: float) -> np.ndarray | None:
        """The photo decoded at ``scale`` (kept); None when it does not decode."""
        if scale not in self._gray:
            gray = read_gray_reduced(self.path, self.size, scale)
            if gray is None:
                self.undecodable = True
                return None
            self._gray[scale] = gray
        return self._gray[scale]

    def features(self, attempt: Attempt) -> tuple[Features, np.ndarray] | None:
        """Features of the photo as ``attempt`` sees it and the 3 x 3 from file pixels to that image's; None
        when the file cannot be decoded. An attempt whose warp the pose cannot draw falls back to no warp."""
        if attempt not in self._features:
            gray = self.gray(attempt.scale)
            if gray is None:
                return None
            to_scaled = file_to_scaled(self.size, gray.shape[:2])
            warp = None if attempt.gsd is None else ground_warp(self.camera, attempt.yaw, attempt.gsd, gray.shape[:2])
            if warp is not None:  # the ground, north up, at the tile's resolution
                to_source, size = warp
                image, inside = warp_view(gray, to_source, size)
                self.warped.add(attempt)
            elif attempt.turns % 4:  # learned features do not turn with the image: the photo is turned instead
                to_source, size = turn_about_centre(gray.shape[:2], attempt.turns)
                image, inside = np.ascontiguousarray(np.rot90(gray, -attempt.turns)), None
            else:
                to_source, image, inside = np.eye(3), gray, None
            self.small = self.small or self.detector.too_small(image.shape)
            feats = self.detector.detect(image, inside)
            self._features[attempt] = (feats, np.linalg.inv(to_source) @ to_scaled)
        return self._features[attempt]

    def finest(self) -> np.ndarray | None:
        """The finest decode of the photo made so far (None before any)."""
        return self._gray[max(self._gray)] if self._gray else None

    def most_features(self) -> int:
        """The most keypoints found at any attempt so far (-1 before any)."""
        return max((len(f) for f, _ in self._features.values()), default=-1)


class Matching:
    """What one ``--matcher`` matches with: its Detector and tile feature cache, or a cascade's, one per member in
    the order they are tried (matching/run.py localize_query)."""

    def __init__(self, opts: MatchOptions, threads: int | None = None, cache_tiles: int = 4096):
        self.name = opts.matcher
        each = opts.each()
        self.stages = [(det, FeatureCache(det, cache_tiles, TILE_CACHE_BYTES // len(each)))
                       for det in (Detector(o, threads) for o in each)]

    @property
    def hits(self) -> int:
        """Tile feature cache hits, every member's."""
        return sum(c.hits for _, c in self.stages)

    @property
    def misses(self) -> int:
        """Tile feature cache misses, every member's."""
        return sum(c.misses for _, c in self.stages)


def _step(k: float) -> float:
    """``k`` rounded to quarter octaves (so tiles of one level share the photo's features), 1 kept exact."""
    return 1.0 if k >= 1.0 else float(2.0 ** (round(4 * math.log2(k)) / 4))


class FeatureCache:
    """Tile features computed once and kept for the ``capacity`` most recently used tiles, within ``budget`` bytes
    (so memory stays flat however many photos a run matches). Descriptors that are whole numbers in 0-255 stored
    as float32 (SIFT's) are kept as bytes and given back as the same float32 values."""

    def __init__(self, detector: Detector, capacity: int = 4096, budget: int = TILE_CACHE_BYTES):
        self.detector, self.capacity, self.budget = detector, capacity, budget
        self._items: OrderedDict[str, tuple[Features | None, int, bool]] = OrderedDict()  # features, bytes, compacted
        self.bytes = 0
        self.hits = self.misses = 0

    def get(self, path: Path) -> Features | None:
        """The features of a tile image (computed once, then from the cache); None when unreadable."""
        key = str(path)
        if key in self._items:
            self.hits += 1
            self._items.move_to_end(key)
            kept, _, compacted = self._items[key]
            return _expanded(kept) if compacted else kept
        self.misses += 1
        gray = read_gray(path)
        feats = None if gray is None else self.detector.detect(gray)
        kept = _compact(feats)
        size = _nbytes(kept)
        self._items[key] = (kept, size, kept is not feats)
        self.bytes += size
        while len(self._items) > 1 and (len(self._items) > self.capacity or self.bytes > self.budget):
            self.bytes -= self._items.popitem(last=False)[1][1]
        return feats


def _nbytes(feats: Features | None) -> int:
    """The bytes of a feature set's arrays."""
    if feats is None:
        return 0
    return sum(a.nbytes for a in (feats.points, feats.descriptors, feats.scores) if a is not None)


def _compact(feats: Features | None) -> Features | None:
    """float32 descriptors that are whole numbers in 0-255 as uint8 (a quarter of the bytes, nothing lost)."""
    d = None if feats is None else feats.descriptors
    if d is None or d.dtype != np.float32 or not len(d) or d.min() < 0 or d.max() > 255 or not np.array_equal(d, np.rint(d)):
        return feats
    return Features(feats.points, d.astype(np.uint8), feats.shape, feats.scores)


def _expanded(feats: Features) -> Features:
    """_compact's inverse: the descriptors as the extractor gave them."""
    return Features(feats.points, feats.descriptors.astype(np.float32), feats.shape, feats.scores)


@dataclass
class Match:
    """A fitted drone-pixel -> tile-pixel transform, or why there is none."""

    matches: int  # correspondences after the ratio test
    inliers: int
    transform: np.ndarray | None  # 3 x 3
    src: np.ndarray  # (inliers, 2) drone pixels
    dst: np.ndarray  # (inliers, 2) tile pixels
    reason: str | None = None
    # every correspondence that passed the ratio test (inliers or not): PnP on relief (matching/pnp.py) picks its own
    all_src: np.ndarray | None = None
    all_dst: np.ndarray | None = None


def fit(detector: Detector, drone: Features, tile: Features, need: int | None = None, warped: bool = False) -> Match:
    """Match drone features to tile features and fit the transform.

    Args:
        detector: the matcher (its ratio test and fit settings).
        drone: the drone view's features.
        tile: the tile's features.
        need: inliers a fit needs (default --min-inliers; a first pass's seeds need fewer: Detector.seed_inliers).
        warped: the drone view was warped by its pose or by a first match (``transform`` auto fits a similarity).

    Returns:
        Match: the transform and inliers, or the reason it failed.
    """
    opts = detector.opts
    need = opts.min_inliers if need is None else need
    empty = np.empty((0, 2), np.float32)
    if len(drone) < need or len(tile) < need:
        return Match(0, 0, None, empty, empty,
                     f"too few features to match (drone {len(drone)}, tile {len(tile)}): too little texture")
    ia, ib = detector.ratio_matches(drone, tile)
    if len(ia) < need:
        return Match(len(ia), 0, None, empty, empty, f"{len(ia)} matches, fewer than the {need} inliers needed")
    model = opts.transform if opts.transform != "auto" else ("similarity" if warped else "homography")
    return robust_fit(drone.points[ia], tile.points[ib], model, opts.reproj_px, need)


def robust_fit(src: np.ndarray, dst: np.ndarray, model: str, reproj_px: float, need: int) -> Match:
    """The transform ``model`` fitted robustly to correspondences ``src`` -> ``dst`` (MAGSAC++ for a homography,
    RANSAC with refinement for the affine and similarity models).

    Args:
        src, dst: (N, 2) matched points.
        model: 'homography', 'affine' or 'similarity'.
        reproj_px: the inlier threshold, in ``dst``'s pixels.
        need: inliers the fit must have.

    Returns:
        The Match (every correspondence kept in all_src / all_dst), or the reason it failed.
    """
    empty = np.empty((0, 2), np.float32)
    if model == "homography":
        h, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, reproj_px, maxIters=10000, confidence=0.9999)
    else:
        estimate = cv2.estimateAffine2D if model == "affine" else cv2.estimateAffinePartial2D
        a, mask = estimate(src, dst, method=cv2.RANSAC, ransacReprojThreshold=reproj_px, maxIters=10000,
                           confidence=0.9999, refineIters=10)
        h = None if a is None else np.vstack([a, [0.0, 0.0, 1.0]])
    if h is None or mask is None:
        return Match(len(src), 0, None, empty, empty, f"no {model} fits the {len(src)} matches")
    keep = mask.ravel().astype(bool)
    n = int(keep.sum())
    if n < need:
        return Match(len(src), n, None, empty, empty, f"{n} inliers, fewer than the {need} needed")
    return Match(len(src), n, h.astype(np.float64), src[keep], dst[keep], all_src=src, all_dst=dst)


def _in_file_pixels(m: Match, file_to_view: np.ndarray) -> Match:
    """A match fitted on a view of the photo, expressed in the photo's own (file) pixels."""
    if m.transform is not None:
        back = np.linalg.inv(file_to_view)
        m.transform = m.transform @ file_to_view
        m.src = apply(back, m.src)[0].astype(np.float32)
        m.all_src = apply(back, m.all_src)[0].astype(np.float32)
    return m


def _undecodable(view: DroneView) -> Match:
    return Match(0, 0, None, np.empty((0, 2), np.float32), np.empty((0, 2), np.float32),
                 f"drone image {view.path} cannot be decoded")


def fit_view(view: DroneView, tile: Features, tile_ground_px: float, stage: int = 0) -> Match:
    """Fit a drone photo against a tile at the tile's scale.

    Args:
        view: the drone view (its features at the attempts made).
        tile: the tile's features.
        tile_ground_px: metres per tile pixel.
        stage: the round of attempts (DroneView.stages: 1 tries the flipped heading).

    Returns:
        The Match of the attempts with the most inliers (a wrong heading can still fit a few dozen: every
        heading is tried); its transform and inliers in the photo's own pixels.
    """
    best = None
    for attempt in view.attempts(tile_ground_px, tile.shape, stage):
        got = view.features(attempt)
        if got is None:
            return _undecodable(view)
        feats, file_to_view = got
        m = fit(view.detector, feats, tile, view.detector.seed_inliers, attempt in view.warped)
        m = _in_file_pixels(m, file_to_view)
        if best is None or (m.transform is not None, m.inliers) > (best.transform is not None, best.inliers):
            best = m
    return best


def rematch(view: DroneView, m: Match, tile: Features) -> Match:
    """The second pass: the photo warped by its first match into the tile's frame and matched again.

    Args:
        view: the drone view (its finest decode is reused).
        m: its first match with the tile (in the photo's pixels).
        tile: the tile's features.

    Returns:
        The composed match (in the photo's pixels) when it gains inliers, else ``m``.
    """
    warped = _in_tile_frame(view, m, tile.shape)
    if warped is None:
        return m
    image, inside, file_to_tile = warped
    det = view.detector
    again = fit(det, det.detect(image, inside), tile, det.seed_inliers, warped=True)
    if again.transform is None or again.inliers <= m.inliers:
        return m
    return _in_file_pixels(again, file_to_tile)


def _in_tile_frame(view: DroneView, m: Match, tile_shape: tuple[int, int]):
    """The photo drawn through its match into the tile's frame: (image, mask of its inside, file -> that frame's
    pixels), or None when the match is degenerate or the photo hardly covers the tile."""
    gray = view.finest()
    if m.transform is None or gray is None:
        return None
    to_decoded = file_to_scaled(view.size, gray.shape[:2])
    decoded_to_tile = m.transform @ np.linalg.inv(to_decoded)
    try:
        to_source = np.linalg.inv(decoded_to_tile)
    except np.linalg.LinAlgError:
        return None
    h, w = tile_shape
    image, inside = warp_view(gray, to_source, (w, h))
    return None if inside.mean() < 0.05 else (image, inside, decoded_to_tile @ to_decoded)


def sharpen(view: DroneView, m: Match, tile_gray: np.ndarray, model: str, correlate: bool) -> Match:
    """The chosen match's final geometry: the photo drawn through it into the tile's frame, its correspondences
    (with ``correlate``, each moved to where local correlation puts it: ground_view.refine_by_correlation) fitted
    again with ``model``. Learned keypoints sit on whole pixels: this is what brings PnP on hills within
    metres.

    Args:
        view: the drone view.
        m: the chosen match (in the photo's pixels).
        tile_gray: the tile's image.
        model: the transform of the final fit (localize fits a similarity for --transform auto).
        correlate: place the correspondences by correlation first (for keypoints on whole pixels).

    Returns:
        The refined match (its ``inliers`` and ``matches`` are still the matching's), or ``m`` when too few
        correspondences fit.
    """
    warped = _in_tile_frame(view, m, tile_gray.shape[:2])
    if warped is None or m.all_src is None or not len(m.all_src):
        return m
    image, _, file_to_tile = warped
    det = view.detector
    src, _ = apply(file_to_tile, m.all_src.astype(np.float64))
    if correlate:
        dst, kept = refine_by_correlation(image, tile_gray, src, m.all_dst)
    else:
        dst, kept = m.all_dst.astype(np.float64), np.ones(len(src), bool)
    if kept.sum() < det.seed_inliers:
        return m
    fine = robust_fit(src[kept].astype(np.float32), dst[kept].astype(np.float32), model, det.opts.reproj_px,
                      det.seed_inliers)
    if fine.transform is None:
        return m
    fine.matches, fine.inliers = m.matches, m.inliers
    return _in_file_pixels(fine, file_to_tile)
