"""Image resizing and pi0.5-style augmentation in numpy (runs inside grain workers; no JAX needed on hosts).

Every geometric operation is one affine map from output pixel centers to input pixel coordinates, sampled
bilinearly with zeros outside the image (`affine_warp`). Pixel (r, c) has its center at (r, c); an image of height h
spans [-0.5, h - 0.5].

Augmentation (openpi `preprocess_observation(train=True)`): non-wrist cameras get a random crop of 95% of each side
at a uniform offset, resized back to full size, then a rotation by a uniform angle in [-5, 5] degrees about the
center (the three compose into one warp); all cameras get color jitter with brightness 0.3, contrast 0.4,
saturation 0.5: factors b ~ U[0.7, 1.3], c ~ U[0.6, 1.4], s ~ U[0.5, 1.5], applied in that order as
x <- b x; x <- mean_gray + c (x - mean_gray); x <- gray + s (x - gray), clipped to [0, 255] (gray = ITU-R 601 luma
of the current image, mean_gray its mean over the image). All randomness comes from the caller's numpy Generator.

Axis legend: h, w image height and width; 3 RGB channels.
"""

from __future__ import annotations

import math

import numpy as np
from jaxtyping import Float
from jaxtyping import UInt8

__all__ = ["affine_warp", "augment_image", "color_jitter", "resize_with_pad", "geometric_matrix"]

LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def affine_warp(
    img: UInt8[np.ndarray, "h w 3"], matrix: Float[np.ndarray, "2 3"], out_hw: tuple[int, int]
) -> Float[np.ndarray, "H W 3"]:
    """Bilinear sample img at matrix @ [r, c, 1] for every output pixel (r, c); zeros outside. float32 out."""
    h, w, ch = img.shape
    oh, ow = out_hw
    rr = np.arange(oh, dtype=np.float64)[:, None]
    cc = np.arange(ow, dtype=np.float64)[None, :]
    # clamping to [-1, h] keeps every tap inside a zero border of 1 (near) and 2 (far) pixels, with the same result:
    # a coordinate beyond -1 or h only ever reaches zeros
    src_r = np.clip(matrix[0, 0] * rr + matrix[0, 1] * cc + matrix[0, 2], -1.0, h)
    src_c = np.clip(matrix[1, 0] * rr + matrix[1, 1] * cc + matrix[1, 2], -1.0, w)
    r0, c0 = np.floor(src_r), np.floor(src_c)
    fr = (src_r - r0).astype(np.float32)[..., None]
    fc = (src_c - c0).astype(np.float32)[..., None]
    pw = w + 3
    padded = np.zeros((h + 3, pw, ch), np.float32)
    padded[1 : h + 1, 1 : w + 1] = img
    flat = padded.reshape(-1, ch)
    base = (r0.astype(np.int64) + 1) * pw + (c0.astype(np.int64) + 1)
    top = flat[base] * (1 - fc) + flat[base + 1] * fc
    bottom = flat[base + pw] * (1 - fc) + flat[base + pw + 1] * fc
    return top * (1 - fr) + bottom * fr


def _lerp_axis(x: np.ndarray, n_out: int, scale: float, offset: float, axis: int) -> np.ndarray:
    """1-D bilinear resampling of x along `axis` at coordinates o * scale + offset (o < n_out), zeros outside.

    Two gathers and a lerp, no BLAS: numpy's threaded matmul stalls badly when grain threads share the cores.
    """
    n_in = x.shape[axis]
    pos = np.clip(np.arange(n_out) * scale + offset, -1.0, n_in)
    i0 = np.floor(pos)
    f = (pos - i0).astype(np.float32)
    i0 = i0.astype(np.int64) + 1  # index into the zero-bordered copy
    pad = [(0, 0)] * x.ndim
    pad[axis] = (1, 2)
    xp = np.pad(x, pad)
    shape = [1] * x.ndim
    shape[axis] = n_out
    f = f.reshape(shape)
    return np.take(xp, i0, axis=axis) * (1 - f) + np.take(xp, i0 + 1, axis=axis) * f


def _to_uint8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def resize_with_pad(img: UInt8[np.ndarray, "h w 3"], out_hw: tuple[int, int]) -> UInt8[np.ndarray, "H W 3"]:
    """Resize keeping the aspect ratio, centered, zero-padded to out_hw (openpi's resize_with_pad); bilinear."""
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be (h, w, 3), found shape {img.shape}")
    h, w = img.shape[:2]
    oh, ow = out_hw
    if (h, w) == (oh, ow):
        return np.asarray(img, dtype=np.uint8)
    scale = min(oh / h, ow / w)
    nh, nw = h * scale, w * scale
    pad_r, pad_c = (oh - nh) / 2.0, (ow - nw) / 2.0
    # output pixel center r maps to input coordinate (r + 0.5 - pad_r) / scale - 0.5; separable: rows, then columns
    out = _lerp_axis(img.astype(np.float32), oh, 1 / scale, (0.5 - pad_r) / scale - 0.5, axis=0)
    out = _lerp_axis(out, ow, 1 / scale, (0.5 - pad_c) / scale - 0.5, axis=1)
    # keep the padding band exactly zero: bilinear taps at the border would otherwise bleed half a pixel of content
    rows = (np.arange(oh) + 0.5 > pad_r) & (np.arange(oh) + 0.5 < oh - pad_r)
    cols = (np.arange(ow) + 0.5 > pad_c) & (np.arange(ow) + 0.5 < ow - pad_c)
    out *= (rows[:, None] & cols[None, :])[..., None]
    return _to_uint8(out)


def geometric_matrix(
    hw: tuple[int, int], crop_frac: float, offset_frac: tuple[float, float], angle_deg: float
) -> np.ndarray:
    """Output->input affine map of crop (side fraction crop_frac at offset_frac in [0,1]^2) -> resize -> rotate.

    The rotation is by angle_deg counterclockwise about the image center, applied after the crop was resized back.
    """
    h, w = hw
    ch, cw = crop_frac * h, crop_frac * w
    top, left = offset_frac[0] * (h - ch), offset_frac[1] * (w - cw)
    cr, cc = (h - 1) / 2.0, (w - 1) / 2.0
    a = math.radians(angle_deg)
    # rotate: output p -> rotated-back point q in the resized crop (inverse rotation; image rows point down)
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    center = np.array([cr, cc])
    # resize-crop: q -> (q + 0.5) * crop/size - 0.5 + top/left
    s = np.diag([ch / h, cw / w])
    lin = s @ rot
    trans = s @ (center - rot @ center) + (s @ np.array([0.5, 0.5])) - 0.5 + np.array([top, left])
    return np.concatenate([lin, trans[:, None]], axis=1)


def color_jitter(
    img: Float[np.ndarray, "h w 3"], brightness: float, contrast: float, saturation: float
) -> Float[np.ndarray, "h w 3"]:
    """Apply the three jitter factors (1 = identity) to a float image in [0, 255], in the order documented above."""
    x = np.clip(img * brightness, 0.0, 255.0)
    mean_gray = float((x @ LUMA).mean())
    x = np.clip(mean_gray + contrast * (x - mean_gray), 0.0, 255.0)
    gray = (x @ LUMA)[..., None]
    return np.clip(gray + saturation * (x - gray), 0.0, 255.0)


def augment_image(
    img: UInt8[np.ndarray, "h w 3"],
    rng: np.random.Generator,
    *,
    geometric: bool,
    crop_frac: float = 0.95,
    max_angle_deg: float = 5.0,
    brightness: float = 0.3,
    contrast: float = 0.4,
    saturation: float = 0.5,
) -> UInt8[np.ndarray, "h w 3"]:
    """One augmented copy of img (same size). geometric=False (wrist cameras): color jitter only."""
    h, w = img.shape[:2]
    if geometric:
        off = (float(rng.uniform()), float(rng.uniform()))
        angle = float(rng.uniform(-max_angle_deg, max_angle_deg))
        x = affine_warp(img, geometric_matrix((h, w), crop_frac, off, angle), (h, w))
    else:
        x = img.astype(np.float32)
    b = float(rng.uniform(1 - brightness, 1 + brightness))
    c = float(rng.uniform(1 - contrast, 1 + contrast))
    s = float(rng.uniform(1 - saturation, 1 + saturation))
    return _to_uint8(color_jitter(x, b, c, s))
