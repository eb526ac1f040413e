"""Resampling a source window onto a level's pixel grid, without aliasing.

Per axis, output pixel j covers source coordinates [start + j*s, start + (j+1)*s)
(coordinates in source pixels, 0 = the window's first pixel edge):
- s >= 1 (level coarser): exact area averaging, i.e. the integral of the
  piecewise-constant source over that interval divided by s, as a weighted
  gather of the few source pixels each interval meets, so any fractional
  start and scale are exact.
- s < 1 (level finer): linear interpolation at the output pixel centre.
Pixels outside the window count as invalid (zero weight). Colour is averaged
premultiplied by validity, so invalid pixels never bleed into valid ones; the
resampled validity is the output's alpha.

Integer factors on aligned windows with no invalid pixel take OpenCV's
INTER_AREA fast path, which computes the same box average.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def area_axis(a: np.ndarray, axis: int, start: float, scale: float, n_out: int) -> np.ndarray:
    """Exact area average along ``axis`` (see module doc).

    Output pixel j is sum_k a[k] * |[k, k+1) n [e_j, e_j+1)| / scale over the
    few source pixels k its interval meets (at most ceil(scale) + 1), summed as
    one weighted gather per term: the same integral a cumulative sum gives,
    without the cumulative sum's strided passes over the whole window.

    Args:
        a: the window, float.
        axis: the axis resampled.
        start: where output pixel 0 starts, in source pixels.
        scale: source pixels per output pixel (>= 1).
        n_out: output pixels.

    Returns:
        The resampled array.
    """
    n_in = a.shape[axis]
    edges = np.clip(start + scale * np.arange(n_out + 1, dtype=np.float64), 0.0, n_in)
    lo, hi = edges[:-1], edges[1:]
    k0 = np.floor(lo).astype(np.int64)
    terms = int(np.max(np.ceil(hi) - k0)) if n_out else 0
    shape = [1] * a.ndim
    shape[axis] = n_out
    out_shape = list(a.shape)
    out_shape[axis] = n_out
    out = np.zeros(out_shape, np.float32)
    for t in range(max(terms, 1)):
        k = k0 + t
        w = np.clip(np.minimum(hi, k + 1) - np.maximum(lo, k), 0.0, None) / scale
        w[k >= n_in] = 0.0
        out += np.take(a, np.minimum(k, n_in - 1), axis=axis) * w.astype(np.float32).reshape(shape)
    return out


def linear_axis(a: np.ndarray, axis: int, start: float, scale: float, n_out: int) -> np.ndarray:
    """Linear interpolation at output pixel centres along ``axis``; zero outside the window.

    Args:
        a: the window, float.
        axis: the axis resampled.
        start: where output pixel 0 starts, in source pixels.
        scale: source pixels per output pixel (< 1: enlarging).
        n_out: output pixels.

    Returns:
        The resampled array.
    """
    a = np.moveaxis(a, axis, 0)
    n_in = a.shape[0]
    centers = start + scale * (np.arange(n_out, dtype=np.float64) + 0.5) - 0.5
    i0 = np.floor(centers).astype(np.int64)
    w = (centers - i0).astype(np.float32).reshape((-1,) + (1,) * (a.ndim - 1))
    padded = np.concatenate([np.zeros((1,) + a.shape[1:], a.dtype), a, np.zeros((1,) + a.shape[1:], a.dtype)])
    lo = np.clip(i0 + 1, 0, n_in + 1)
    hi = np.clip(i0 + 2, 0, n_in + 1)
    out = padded[lo] * (1 - w) + padded[hi] * w
    return np.moveaxis(out.astype(np.float32), 0, axis)


def resample_axis(a, axis, start, scale, n_out):
    """Resample ``a`` along ``axis``: area averaging when shrinking (scale >= 1), linear when enlarging.

    Args:
        a, axis, start, scale, n_out: as :func:`area_axis`.

    Returns:
        The resampled array.
    """
    fn = area_axis if scale >= 1 else linear_axis
    return fn(a, axis, start, scale, n_out)


def resample_window(
    rgb: np.ndarray,
    valid: np.ndarray | None,
    start_y: float,
    start_x: float,
    scale_y: float,
    scale_x: float,
    out_h: int,
    out_w: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Resample a source window to (out_h, out_w), validity weighted.

    Args:
        rgb: uint8 (h, w, 3).
        valid: validity weights (h, w) in [0, 1] (uint8 or float), or None when every pixel is valid.
        start_y, start_x: where the output grid starts inside the window, source pixels.
        scale_y, scale_x: source pixels per output pixel.
        out_h, out_w: the output size.

    Returns:
        (rgb uint8 (out_h, out_w, 3), alpha float32 (out_h, out_w) in [0, 1], or None when the fast path ran and
        every output pixel is fully valid).
    """
    f = scale_x
    aligned = (
        valid is None
        and scale_x == scale_y
        and f >= 1
        and float(f).is_integer()
        and start_x == 0
        and start_y == 0
        and rgb.shape[0] == out_h * f
        and rgb.shape[1] == out_w * f
    )
    if aligned:
        if f == 1:
            out = np.ascontiguousarray(rgb)
        else:
            out = cv2.resize(rgb, (out_w, out_h), interpolation=cv2.INTER_AREA)
        return out, None

    if valid is None:
        valid = np.ones(rgb.shape[:2], np.uint8)
    stack = np.empty(rgb.shape[:2] + (4,), np.float32)
    weight = valid.astype(np.float32, copy=False)
    stack[..., :3] = rgb * weight[..., None]
    stack[..., 3] = weight
    # resample the axis that shrinks most first: less work for the second pass
    passes = [(0, start_y, scale_y, out_h), (1, start_x, scale_x, out_w)]
    passes.sort(key=lambda p: -p[2])
    for axis, start, scale, n in passes:
        stack = resample_axis(stack, axis, start, scale, n)
    return _unpremultiply(stack)


def _unpremultiply(stack: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 4) colour premultiplied by validity, and validity -> (uint8 colour, alpha in [0, 1])."""
    alpha = np.clip(stack[..., 3], 0.0, 1.0)
    safe = np.where(alpha > 1e-6, stack[..., 3], 1.0)
    colour = np.clip(stack[..., :3] / safe[..., None] + 0.5, 0, 255).astype(np.uint8)
    colour[alpha <= 1e-6] = 0
    return colour, alpha


def halve(rgb: np.ndarray, alpha: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """The next coarser level of a band: exact 2x2 area average, odd edges padded as invalid."""
    h, w = rgb.shape[:2]
    oh, ow = (h + 1) // 2, (w + 1) // 2
    if alpha is None and h % 2 == 0 and w % 2 == 0:
        return cv2.resize(rgb, (ow, oh), interpolation=cv2.INTER_AREA), None
    # premultiplied by validity, padded with invalid pixels, then the mean of each 2 x 2 block
    stack = np.zeros((oh * 2, ow * 2, 4), np.float32)
    weight = np.ones((h, w), np.float32) if alpha is None else alpha.astype(np.float32, copy=False)
    stack[:h, :w, :3] = rgb * weight[..., None]
    stack[:h, :w, 3] = weight
    blocks = stack.reshape(oh, 2, ow, 2, 4).sum(axis=(1, 3)) * np.float32(0.25)
    return _unpremultiply(blocks)


def source_span(start_level_px: int, n_level_px: int, scale: float, margin: int) -> tuple[int, int, float]:
    """The source pixels a run of level pixels needs.

    Args:
        start_level_px: the first level pixel.
        n_level_px: how many level pixels.
        scale: source pixels per level pixel.
        margin: extra source pixels each side, for interpolation.

    Returns:
        (first source pixel, source pixel count, fractional start of the level grid inside that range).
    """
    lo = start_level_px * scale
    hi = (start_level_px + n_level_px) * scale
    s0 = math.floor(lo + 1e-9) - margin
    s1 = math.ceil(hi - 1e-9) + margin
    return s0, s1, lo - s0
