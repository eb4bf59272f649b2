"""Image warps against scipy.ndimage, resize-with-pad geometry, and augmentation determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from amc_jax.data import image
from amc_jax.typing import unchecked


def _img(h=20, w=28, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("crop,angle", [(0.9, 4.0), (0.5, -30.0), (1.0, 90.0)])
def test_affine_warp_matches_scipy_map_coordinates(crop, angle):
    img = _img()
    m = image.geometric_matrix(img.shape[:2], crop, (0.3, 0.7), angle)
    m[:, 2] += [3.0, -5.0]  # push part of the output far outside the input
    got = image.affine_warp(img, m, (20, 28))
    rr, cc = np.meshgrid(np.arange(20.0), np.arange(28.0), indexing="ij")
    coords = np.stack([m[0, 0] * rr + m[0, 1] * cc + m[0, 2], m[1, 0] * rr + m[1, 1] * cc + m[1, 2]])
    ref = np.stack(
        [ndimage.map_coordinates(img[..., ch].astype(np.float64), coords, order=1, mode="grid-constant", cval=0.0)
         for ch in range(3)], axis=-1,
    )  # fmt: skip
    np.testing.assert_allclose(got, ref, atol=1e-3)


def test_identity_geometry_is_exact():
    img = _img()
    m = image.geometric_matrix(img.shape[:2], 1.0, (0.0, 0.0), 0.0)
    np.testing.assert_allclose(m, [[1, 0, 0], [0, 1, 0]], atol=1e-12)
    np.testing.assert_array_equal(image.affine_warp(img, m, img.shape[:2]), img.astype(np.float32))


def test_crop_maps_corners_into_the_crop_window():
    h, w = 40, 60
    m = image.geometric_matrix((h, w), 0.95, (1.0, 0.0), 0.0)  # bottom-left crop
    top, left = 1.0 * (h - 0.95 * h), 0.0
    # output edge (-0.5, -0.5) maps to the crop's top-left edge, output far edge to its far edge
    p0 = m[:, :2] @ [-0.5, -0.5] + m[:, 2]
    p1 = m[:, :2] @ [h - 0.5, w - 0.5] + m[:, 2]
    np.testing.assert_allclose(p0, [top - 0.5, left - 0.5], atol=1e-9)
    np.testing.assert_allclose(p1, [top + 0.95 * h - 0.5, left + 0.95 * w - 0.5], atol=1e-9)


def test_rotation_keeps_center_and_rotates_by_angle():
    m = image.geometric_matrix((41, 41), 1.0, (0.0, 0.0), 5.0)
    np.testing.assert_allclose(m[:, :2] @ [20, 20] + m[:, 2], [20, 20], atol=1e-9)
    v = m[:, :2] @ [0.0, 1.0]
    assert math.isclose(abs(math.degrees(math.atan2(v[0], v[1]))), 5.0, abs_tol=1e-9)


def test_resize_with_pad_keeps_aspect_and_zero_pads():
    img = np.full((10, 20, 3), 200, np.uint8)
    out = image.resize_with_pad(img, (32, 32))
    assert out.shape == (32, 32, 3) and out.dtype == np.uint8
    # content occupies rows 8..23 (16 rows = 10 * 1.6), the rest is padding
    rows = np.where(out[:, 16, 0] > 0)[0]
    assert rows.min() == 8 and rows.max() == 23
    assert np.all(out[:8] == 0) and np.all(out[24:] == 0)
    assert np.all(out[9:23, 1:31] == 200)
    np.testing.assert_array_equal(image.resize_with_pad(img, (10, 20)), img)
    with unchecked(), pytest.raises(ValueError, match=r"\(h, w, 3\)"):
        image.resize_with_pad(np.zeros((4, 4)), (8, 8))


@pytest.mark.parametrize("hw,out", [((10, 20), (32, 32)), ((96, 96), (224, 224)), ((30, 17), (12, 9))])
def test_resize_with_pad_matches_scipy(hw, out):
    img = _img(*hw, seed=4)
    h, w = hw
    scale = min(out[0] / h, out[1] / w)
    pad_r, pad_c = (out[0] - h * scale) / 2, (out[1] - w * scale) / 2
    rr, cc = np.meshgrid(np.arange(out[0]), np.arange(out[1]), indexing="ij")
    coords = np.stack([(rr + 0.5 - pad_r) / scale - 0.5, (cc + 0.5 - pad_c) / scale - 0.5])
    ref = np.stack(
        [ndimage.map_coordinates(img[..., ch].astype(np.float64), coords, order=1, mode="grid-constant", cval=0.0)
         for ch in range(3)], axis=-1,
    )  # fmt: skip
    inside = (rr + 0.5 > pad_r) & (rr + 0.5 < out[0] - pad_r) & (cc + 0.5 > pad_c) & (cc + 0.5 < out[1] - pad_c)
    ref = np.clip(np.rint(ref * inside[..., None]), 0, 255)
    got = image.resize_with_pad(img, out).astype(np.float64)
    assert np.max(np.abs(got - ref)) <= 1.0  # rounding of float32 vs float64 at .5 boundaries
    assert np.mean(got != ref) < 0.05


def test_color_jitter_identity_and_reference():
    x = _img().astype(np.float32)
    np.testing.assert_allclose(image.color_jitter(x, 1.0, 1.0, 1.0), x, atol=1e-4)
    b, c, s = 1.2, 0.7, 1.3
    y = np.clip(x * b, 0, 255)
    g = y @ np.array([0.299, 0.587, 0.114])
    y = np.clip(g.mean() + c * (y - g.mean()), 0, 255)
    g = (y @ np.array([0.299, 0.587, 0.114]))[..., None]
    ref = np.clip(g + s * (y - g), 0, 255)
    np.testing.assert_allclose(image.color_jitter(x, b, c, s), ref, atol=1e-3)


def test_augment_deterministic_by_seed_and_varies():
    img = _img(32, 32)
    a = image.augment_image(img, np.random.default_rng(7), geometric=True)
    b = image.augment_image(img, np.random.default_rng(7), geometric=True)
    c = image.augment_image(img, np.random.default_rng(8), geometric=True)
    np.testing.assert_array_equal(a, b)
    assert a.shape == img.shape and a.dtype == np.uint8
    assert not np.array_equal(a, c)
    # wrist cameras: color only, so a constant image stays constant
    flat = np.full((16, 16, 3), 100, np.uint8)
    w = image.augment_image(flat, np.random.default_rng(1), geometric=False)
    assert np.all(w == w[0, 0])
