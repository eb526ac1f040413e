"""A drone photo seen as the map sees it: warped onto flat ground, north up, at a tile's resolution.

A query whose pose gives its attitude (roll, pitch, yaw) and height h above the
ground, but not its position, already fixes how the ground appears in it up to
a shift: put the camera at (0, 0, h) over flat ground z = 0. A ground point
(X, Y, 0) is seen at the pixel-edge image point

    p ~ K R^T (X, Y, -h)^T = K R^T [e1 e2 -h e3] (X, Y, 1)^T = P (X, Y, 1)^T

(R camera -> world, docs/conventions.md; K the camera model's intrinsics). An
*ortho* grid of ``gsd`` metres a pixel, north up, over the bounding box of the
footprint, maps its OpenCV pixel (c, r) to (X, Y) = (x0 + (c + 1/2) gsd,
y1 - (r + 1/2) gsd): the 3 x 3 ``A``. So ortho pixels -> file pixels is

    T = E P A

with E from the camera model's pixel edges to the decoded file's OpenCV pixels
(matching/estimate.py's edges_to_file). A match fitted on the warped image
(ortho -> tile pixels, H_o) is the photo's own match composed: H = H_o T^-1,
and every output stays in the photo's pixels.

A heading may be wrong (flipped by 180 degrees) or unknown: the warp can be drawn
for another yaw, which turns the ortho about its centre; learned features are not
rotation-invariant, so localize tries the pose's heading and then its flip (or,
with no heading, four turns).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..geo.camera import rotation
from .estimate import QueryCamera, apply, edges_to_file

MAX_SIDE = 1536  # pixels: a warped view larger than this is drawn coarser (its gsd grows)
MAX_RANGE = 8.0  # a footprint corner farther than this many heights from the nadir: the view is not warped
BORDER = 3  # pixels: keypoints this close to the warped view's edge (the footprint's outline) are dropped


def ground_homography(cam: QueryCamera, yaw: float) -> np.ndarray | None:
    """P: ground (X, Y) relative to the point under the camera -> pixel-edge image coordinates, for the pose's
    roll, pitch, height and intrinsics and the heading ``yaw``; None when the pose lacks any of them."""
    k = cam.intrinsics()
    if k is None or not np.isfinite([cam.roll, cam.pitch, yaw, cam.alt]).all() or not cam.alt > 0:
        return None
    r = rotation([cam.roll], [cam.pitch], [yaw])[0]
    return k @ r.T @ np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -cam.alt]])


def footprint_box(p: np.ndarray, cam: QueryCamera) -> tuple[float, float, float, float] | None:
    """The ground bounding box (minx, miny, maxx, maxy) of the image's corners through P^-1; None when a corner
    looks above the horizon or farther than MAX_RANGE heights."""
    xy, w = apply(np.linalg.inv(p), cam.corners())
    if not (np.all(w > 0) or np.all(w < 0)):
        return None
    if not np.isfinite(xy).all() or np.hypot(xy[:, 0], xy[:, 1]).max() > MAX_RANGE * cam.alt:
        return None
    return float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max())


def ground_warp(cam: QueryCamera, yaw: float, gsd: float, file_shape: tuple[int, int]):
    """The warp of a decoded photo onto the ground.

    Args:
        cam: the query's camera (intrinsics and attitude in the camera model's pixels).
        yaw: the heading to warp with (the pose's, its flip, or a guess).
        gsd: metres a pixel of the warped view (the tile's), raised when the view would exceed MAX_SIDE.
        file_shape: (h, w) of the decoded image (any size; the intrinsics are scaled to it).

    Returns:
        (T, (width, height)): the 3 x 3 from the warped view's OpenCV pixels to the decoded image's, and the
        warped view's size; None when the pose cannot warp (no attitude, height or intrinsics; a view to the horizon).
    """
    p = ground_homography(cam, yaw)
    if p is None:
        return None
    box = footprint_box(p, cam)
    if box is None:
        return None
    minx, miny, maxx, maxy = box
    gsd = max(gsd, (maxx - minx) / MAX_SIDE, (maxy - miny) / MAX_SIDE)
    w, h = max(1, math.ceil((maxx - minx) / gsd)), max(1, math.ceil((maxy - miny) / gsd))
    a = np.array([[gsd, 0.0, minx + 0.5 * gsd], [0.0, -gsd, maxy - 0.5 * gsd], [0.0, 0.0, 1.0]])
    t = edges_to_file((cam.width, cam.height), file_shape) @ p @ a
    return t, (w, h)


def turn_about_centre(shape: tuple[int, int], quarter_turns: int) -> tuple[np.ndarray, tuple[int, int]]:
    """3 x 3 from an image of ``shape`` (h, w) turned clockwise by ``quarter_turns`` x 90 degrees (OpenCV
    pixels) back to the original's, and the turned image's (width, height)."""
    h, w = shape
    q = quarter_turns % 4
    back = {0: np.eye(3),
            1: np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, h - 1.0], [0.0, 0.0, 1.0]]),
            2: np.array([[-1.0, 0.0, w - 1.0], [0.0, -1.0, h - 1.0], [0.0, 0.0, 1.0]]),
            3: np.array([[0.0, -1.0, w - 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])}[q]
    return back, ((h, w) if q % 2 else (w, h))


def warp_view(gray: np.ndarray, to_source: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """An image drawn through a 3 x 3 map.

    Args:
        gray: the source image.
        to_source: output pixels -> ``gray``'s (OpenCV coordinates).
        size: the output's (width, height).

    Returns:
        (the image, its outside filled with the source's mean grey; the mask of output pixels at least BORDER
        pixels inside the source).
    """
    fill = float(gray.mean()) if gray.size else 0.0
    out = cv2.warpPerspective(gray, to_source, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
    inside = cv2.warpPerspective(np.full(gray.shape, 255, np.uint8), to_source, size,
                                 flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=0)
    if BORDER:
        inside = cv2.erode(inside, np.ones((2 * BORDER + 1, 2 * BORDER + 1), np.uint8))
    return out, inside > 0


PATCH = 7  # half-size of the patch whose correlation places a match to a fraction of a pixel
SEARCH = 3  # pixels searched each way around the match


def refine_by_correlation(image: np.ndarray, target: np.ndarray, src: np.ndarray, dst: np.ndarray,
                          min_score: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """Matches between two aligned images placed by local correlation, to a fraction of a pixel.

    Args:
        image: the view, warped into ``target``'s frame (so a match is near the identity).
        target: the other image (a tile).
        src: (N, 2) match points in ``image`` (OpenCV pixels).
        dst: (N, 2) their matches in ``target``.
        min_score: a patch whose best normalised correlation is below this keeps no match.

    Returns:
        (refined dst (N, 2), kept (N,) bool): each ``src`` patch's best place in ``target`` within SEARCH pixels
        of its match, the peak fitted by a parabola in each direction; kept where the peak is inside the search
        window and scores at least ``min_score``.
    """
    out, kept = dst.astype(np.float64).copy(), np.zeros(len(src), bool)
    h, w = image.shape[:2]
    th, tw = target.shape[:2]
    r = PATCH + SEARCH
    for i, ((x, y), (u, v)) in enumerate(zip(np.rint(src).astype(int), np.rint(dst).astype(int))):
        if not (PATCH <= x < w - PATCH and PATCH <= y < h - PATCH and r <= u < tw - r and r <= v < th - r):
            continue
        patch = image[y - PATCH:y + PATCH + 1, x - PATCH:x + PATCH + 1]
        if patch.std() < 2.0:
            continue
        area = target[v - r:v + r + 1, u - r:u + r + 1]
        score = cv2.matchTemplate(area, patch, cv2.TM_CCOEFF_NORMED)
        _, best, _, (bx, by) = cv2.minMaxLoc(score)
        if best < min_score or not (0 < bx < 2 * SEARCH and 0 < by < 2 * SEARCH):
            continue
        dx = _parabola(score[by, bx - 1], best, score[by, bx + 1])
        dy = _parabola(score[by - 1, bx], best, score[by + 1, bx])
        # the patch's centre sits at src's rounded pixel: carry its fraction over
        out[i] = (u - SEARCH + bx + dx + (src[i, 0] - x), v - SEARCH + by + dy + (src[i, 1] - y))
        kept[i] = True
    return out, kept


def _parabola(a: float, b: float, c: float) -> float:
    """The offset of the peak of a parabola through (-1, a), (0, b), (1, c)."""
    d = a - 2 * b + c
    return 0.0 if d >= 0 else float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))
