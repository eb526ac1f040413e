"""The domain gap between drone and satellite views: seeded exposure, colour, cloud shadows, haze, blur and
sensor noise on a rendered view.

The arithmetic is numpy's float32 arithmetic step for step (a float32 image, the draws as numpy makes them),
compiled in two passes around OpenCV's blur: on a 4000 x 2250 view the ten numpy passes over its 27 million
values and the noise's 216 MB took as long as drawing the view. The noise is drawn inside the second pass from
the view's own numpy Generator (numba's Generator is numpy's algorithm and advances the same state: the same
draws, without writing 27 million of them to memory and reading them back). tests/test_render.py checks the
bytes against the numpy steps.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

from ..errors import UsageError

STYLES = {
    "none": {},
    "mild": {"exposure": 0.15, "colour": 0.06, "blur": 0.6, "noise": 3.0, "haze": 0.08, "shadows": 0.15},
    "strong": {"exposure": 0.3, "colour": 0.12, "blur": 1.2, "noise": 6.0, "haze": 0.2, "shadows": 0.3},
}
_f32 = np.float32


def apply_style(img: np.ndarray, style: str, seed: int) -> np.ndarray:
    """A controllable domain gap between drone and satellite views.

    Args:
        img: RGB uint8 (h, w, 3).
        style: one of STYLES ("none" returns the image unchanged).
        seed: the image's own seed (its exposure, colour, shadow and haze draws).

    Returns:
        The styled image.

    Raises:
        UsageError: an unknown style.
    """
    p = STYLES.get(style)
    if p is None:
        raise UsageError(f"--style {style!r}: choose one of {', '.join(STYLES)}")
    if not p:
        return img
    rng = np.random.default_rng(seed)
    exposure = _f32(1.0 + rng.uniform(-p["exposure"], p["exposure"]))
    colour = 1.0 + rng.uniform(-p["colour"], p["colour"], size=3)
    h, w = img.shape[:2]
    # soft cloud-like shadows: a smooth random field, darkening up to `shadows`
    field = cv2.resize(rng.uniform(0, 1, (4, 4)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    haze = rng.uniform(0, p["haze"])
    out = np.empty(img.shape, np.float32)
    _lit(np.ascontiguousarray(img), field, exposure, colour, _f32(p["shadows"]), _f32(1 - haze), _f32(210.0 * haze), out)
    sigma = rng.uniform(0, p["blur"])
    if sigma > 0.05:
        cv2.GaussianBlur(out, (0, 0), sigma, dst=out)
    styled = np.empty(img.shape, np.uint8)
    _noisy(out, rng, float(p["noise"]), styled)  # normal(0, s) is s times the standard normal draws, in order
    return styled


@numba.njit(cache=True, nogil=True)
def _lit(img, field, exposure, colour, shadows, keep, haze, out):
    """Exposure (float32), colour (float64, rounded to float32), the shadow field's darkening and the haze, as
    numpy's float32 steps round them."""
    one, zero = _f32(1.0), _f32(0.0)
    for i in range(img.shape[0]):
        for j in range(img.shape[1]):
            shade = one - shadows * min(max(field[i, j], zero), one)
            for c in range(3):
                x = _f32(img[i, j, c]) * exposure
                x = _f32(np.float64(x) * colour[c])
                x = x * shade
                out[i, j, c] = x * keep + haze


@numba.njit(cache=True, nogil=True)
def _noisy(out, rng, scale, styled):
    """Sensor noise, ``scale`` times ``rng``'s standard normal draws in C order (rng.standard_normal(out.shape)'s),
    added (in float64, rounded to float32), then rounded to uint8 as numpy's clip and cast do."""
    half, lo, hi = _f32(0.5), _f32(0.0), _f32(255.0)
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            for c in range(3):
                x = _f32(np.float64(out[i, j, c]) + (0.0 + scale * rng.standard_normal())) + half
                styled[i, j, c] = np.uint8(min(max(x, lo), hi))
