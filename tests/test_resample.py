"""Resampling against naive references written independently here."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gtauav_build.tiles.resample import area_axis, halve, linear_axis, resample_window


def naive_area_1d(a, start, scale, n_out):
    """Integral of the piecewise-constant signal over each output interval, by overlaps."""
    out = np.zeros(n_out)
    for j in range(n_out):
        lo, hi = start + j * scale, start + (j + 1) * scale
        total = 0.0
        for k in range(len(a)):
            overlap = max(0.0, min(hi, k + 1) - max(lo, k))
            total += overlap * a[k]
        out[j] = total / scale
    return out


@settings(max_examples=100, deadline=None)
@given(n=st.integers(3, 40), start=st.floats(0, 3), scale=st.floats(1, 4.5), seed=st.integers(0, 99))
def test_area_axis_matches_overlap_integral(n, start, scale, seed):
    a = np.random.default_rng(seed).uniform(0, 255, n)
    n_out = max(1, int((n - start) // scale))
    got = area_axis(a[:, None], 0, start, scale, n_out)[:, 0]
    np.testing.assert_allclose(got, naive_area_1d(a, start, scale, n_out), rtol=0, atol=1e-3)


@settings(max_examples=50, deadline=None)
@given(n=st.integers(12, 60), start=st.floats(0, 3), scale=st.floats(4.5, 12), seed=st.integers(0, 99))
def test_area_axis_large_factors_along_the_second_axis(n, start, scale, seed):
    a = np.random.default_rng(seed).uniform(0, 255, (3, n, 2))
    n_out = max(1, int((n - start) // scale))
    got = area_axis(a, 1, start, scale, n_out)
    for i in range(3):
        for c in range(2):
            np.testing.assert_allclose(got[i, :, c], naive_area_1d(a[i, :, c], start, scale, n_out), rtol=0, atol=1e-3)


def test_halve_with_partial_alpha_weights_colour_by_validity():
    rgb = np.random.default_rng(3).integers(0, 256, (6, 5, 3), dtype=np.uint8)
    alpha = np.random.default_rng(4).uniform(0, 1, (6, 5)).astype(np.float32)
    out, a = halve(rgb, alpha)
    pad_w = np.zeros((6, 6))
    pad_w[:, :5] = alpha
    pad_c = np.zeros((6, 6, 3))
    pad_c[:, :5] = rgb * alpha[..., None]
    s = pad_c.reshape(3, 2, 3, 2, 3).sum(axis=(1, 3))
    n = pad_w.reshape(3, 2, 3, 2).sum(axis=(1, 3))
    np.testing.assert_allclose(a, n / 4, atol=1e-6)
    assert np.abs(out - s / n[..., None]).max() <= 0.5 + 1e-4


@settings(max_examples=100, deadline=None)
@given(n=st.integers(3, 40), start=st.floats(0, 2), scale=st.floats(0.1, 0.99), seed=st.integers(0, 99))
def test_linear_axis_matches_np_interp(n, start, scale, seed):
    a = np.random.default_rng(seed).uniform(0, 255, n)
    n_out = max(1, int((n - 1 - start) / scale) - 1)
    centers = start + scale * (np.arange(n_out) + 0.5) - 0.5
    inside = (centers >= 0) & (centers <= n - 1)
    got = linear_axis(a[:, None], 0, start, scale, n_out)[:, 0]
    np.testing.assert_allclose(got[inside], np.interp(centers[inside], np.arange(n), a), atol=1e-3)


def test_integer_fast_path_equals_block_mean():
    rgb = np.random.default_rng(1).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    out, alpha = resample_window(rgb, None, 0.0, 0.0, 4.0, 4.0, 16, 24)
    assert alpha is None
    ref = rgb.reshape(16, 4, 24, 4, 3).astype(np.float64).mean(axis=(1, 3))
    assert np.abs(out - ref).max() <= 0.5 + 1e-9


def test_invalid_pixels_do_not_bleed():
    rgb = np.full((8, 8, 3), 200, np.uint8)
    rgb[:, 4:] = 0  # garbage under invalid pixels
    valid = np.zeros((8, 8), np.uint8)
    valid[:, :4] = 1
    valid[:, 4:6] = 0
    out, alpha = resample_window(rgb, valid, 0.0, 0.0, 4.0, 4.0, 2, 2)
    np.testing.assert_allclose(alpha, [[1.0, 0.0], [1.0, 0.0]])
    assert (out[:, 0] == 200).all()
    # a half-valid output pixel keeps the colour of its valid part
    out2, alpha2 = resample_window(rgb, valid, 0.0, 2.0, 4.0, 4.0, 2, 1)
    np.testing.assert_allclose(alpha2, 0.5)
    assert (out2 == 200).all()


@pytest.mark.parametrize("h,w", [(8, 8), (7, 9)])
def test_halve_is_area_average_with_odd_padding(h, w):
    rgb = np.random.default_rng(2).integers(0, 256, (h, w, 3), dtype=np.uint8)
    out, alpha = halve(rgb, None)
    oh, ow = (h + 1) // 2, (w + 1) // 2
    pad = np.zeros((oh * 2, ow * 2, 3))
    pad[:h, :w] = rgb
    wts = np.zeros((oh * 2, ow * 2))
    wts[:h, :w] = 1
    s = pad.reshape(oh, 2, ow, 2, 3).sum(axis=(1, 3))
    n = wts.reshape(oh, 2, ow, 2).sum(axis=(1, 3))
    assert np.abs(out - s / n[..., None]).max() <= 0.5 + 1e-6
    if h % 2 or w % 2:
        np.testing.assert_allclose(alpha, n / 4)
    else:
        assert alpha is None


@pytest.mark.parametrize("scale", [1.5, 0.75, 2.5, 0.5])
def test_opencv_block_equals_exact_resampling(tmp_path, scale):
    """The OpenCV path for rational scales gives the exact (numpy) resampling, to rounding."""
    from gtauav_build.tiles.level_stream import _opencv_block, rational_scale
    from gtauav_build.tiles.resample import resample_window, source_span
    from gtauav_build.tiles.source import open_mosaic

    from .conftest import smooth_rgb, write_geotiff

    src = write_geotiff(tmp_path / "m.tif", smooth_rgb(240, 240, seed=9))
    pq = rational_scale(scale)
    with open_mosaic(src) as m:
        r, c, n, w = 8 * pq[1], 12 * pq[1], 8 * pq[1], 16 * pq[1]
        fast, alpha = _opencv_block(m, r, n, c, w, pq)
        assert alpha is None
        margin = 1 if scale < 1 else 0
        s0, s1, sy = source_span(r, n, scale, margin)
        c0, c1, sx = source_span(c, w, scale, margin)
        rgb, valid = m.read(s0, s1, c0, c1)
        ref, _ = resample_window(rgb, np.ones(rgb.shape[:2], np.uint8), sy, sx, scale, scale, n, w)
        assert np.abs(fast.astype(int) - ref.astype(int)).max() <= 1
        assert rational_scale(1 / 3 + 1e-6) is None
