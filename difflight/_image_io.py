"""Reading and writing images: 8- and 16-bit PNG, EXR (float) where imageio has a backend.

Writing 8 bits mirrors what GL stores in an RGBA8 framebuffer: each channel is clamped to [0, 1]
and rounded to the nearest of the 256 levels, `q = rint(255 clamp(x, 0, 1))` (the GL spec's
conversion of a normalised float to unsigned byte; Mesa's `_mesa_float_to_unorm` rounds half
to even, as `np.rint` does). 16 bits: `q = rint(65535 clamp(x, 0, 1))`. Reading inverts this
without gamma: `x = q / 255` or `q / 65535`, the values a GL framebuffer holds; `srgb=True`
decodes the sRGB transfer function first (for photographs). Every write is atomic.
"""

from __future__ import annotations

import os
import warnings

import imageio.v3 as iio
import numpy as np

from ._atomic import atomic_write_bytes
from ._png16 import decode_png16, encode_png16, has_chunk, png_header

__all__ = ["save_image", "load_image", "srgb_to_linear", "linear_to_srgb", "quantize",
           "exr_writable"]

_EXR_FIX = ("no imageio backend here reads or writes EXR: OpenCV's EXR codec needs "
            "OPENCV_IO_ENABLE_OPENEXR=1 in the environment before it starts (and `pip install "
            "'opencv-python-headless<5'` if OpenCV is missing: OpenCV 5's wheels have no EXR "
            "codec); or use a 16-bit PNG (bits=16)")
_IMREAD_UNCHANGED = -1   # cv2.IMREAD_UNCHANGED: keep float samples and alpha


def _encode_exr(a: np.ndarray) -> bytes:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")       # imageio warns before it fails
        return iio.imwrite("<bytes>", np.asarray(a, np.float32), extension=".exr")


def exr_writable() -> bool:
    """Whether `save_image` can write `.exr` files here (a 1 x 1 image written to memory), so
    a command can refuse an EXR output before it runs rather than after."""
    try:
        _encode_exr(np.zeros((1, 1, 4)))
        return True
    except Exception:
        return False


def _read_exr(data: bytes) -> np.ndarray:
    """An EXR file's samples as stored (float, with alpha), RGB(A) order.

    imageio's OpenCV plugin reads with IMREAD_COLOR by default, which drops alpha and converts
    to 8 bits; it is asked for the samples unchanged (and converts OpenCV's BGR(A) to RGB(A)).
    Other EXR backends are tried after it."""
    try:
        return np.asarray(iio.imread(data, extension=".exr", plugin="opencv",
                                     flags=_IMREAD_UNCHANGED))
    except Exception:  # no OpenCV or no EXR codec in it: whatever imageio has
        return np.asarray(iio.imread(data, extension=".exr"))


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The sRGB decoding function (IEC 61966-2-1): `c / 12.92` up to 0.04045, else
    `((c + 0.055) / 1.055) ** 2.4`."""
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB encoding function, the inverse of `srgb_to_linear`."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.0031308, 12.92 * x,
                    1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)


def quantize(x, bits: int = 8) -> np.ndarray:
    """GL's float -> unsigned normalised integer: `rint((2^bits - 1) clamp(x, 0, 1))`.

    Computed in the input's float precision (float32 input, as in GL, stays float32).
    """
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits!r}")
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    top = a.dtype.type(2 ** bits - 1)
    return np.rint(np.clip(a, 0, 1) * top).astype(np.uint8 if bits == 8 else np.uint16)


def _as_image(rgba, path) -> np.ndarray:
    a = np.asarray(rgba)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[-1] in (2, 3, 4))):
        raise ValueError(f"cannot save {path}: an image must have shape (H, W), (H, W, 3) or "
                         f"(H, W, 4), got {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"cannot save {path}: the image is empty (shape {a.shape})")
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        raise ValueError(f"cannot save {path}: the image contains NaN or inf")
    return a


def save_image(path: str | os.PathLike, rgba, bits: int = 8) -> None:
    """Write a float image in [0, 1] (row 0 at the top) to `path`, atomically.

    The format follows the extension: `.png` with `bits=8` or `bits=16` (quantised as GL does,
    see the module docs), `.exr` as float32 (needs an imageio EXR backend; otherwise a
    `ValueError` says what to install), other extensions imageio knows with `bits=8`.
    """
    path = os.fspath(path)
    a = _as_image(rgba, path)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".exr":
        try:
            data = _encode_exr(a)
        except Exception as err:  # imageio raises OSError/ValueError/ImportError by backend
            raise ValueError(f"cannot write {path}: {_EXR_FIX} ({type(err).__name__})") from None
    elif bits == 16:
        if ext != ".png":
            raise ValueError(f"cannot write {path}: 16-bit images are written as PNG; use a "
                             ".png file name or bits=8")
        data = encode_png16(quantize(a, 16))
    elif bits == 8:
        try:
            data = iio.imwrite("<bytes>", quantize(a, 8), extension=ext or ".png")
        except Exception as err:
            raise ValueError(f"cannot write {path}: imageio cannot write {ext or 'this'} files "
                             f"({type(err).__name__}: {err}); use .png") from None
    else:
        raise ValueError(f"bits must be 8 or 16, got {bits!r}")
    atomic_write_bytes(path, data)


def _to_rgba(a: np.ndarray, path) -> np.ndarray:
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.stack([a, a, a, np.ones_like(a)], -1)
    elif a.ndim == 3 and a.shape[-1] == 2:
        a = np.concatenate([np.repeat(a[..., :1], 3, -1), a[..., 1:]], -1)
    elif a.ndim == 3 and a.shape[-1] == 3:
        a = np.concatenate([a, np.ones_like(a[..., :1])], -1)
    elif not (a.ndim == 3 and a.shape[-1] == 4):
        raise ValueError(f"{path}: unsupported image shape {a.shape} (expected grey, RGB or "
                         "RGBA, one frame)")
    return a


def load_image(path: str | os.PathLike, srgb: bool = False) -> np.ndarray:
    """Read an image as float64 `(H, W, 4)` RGBA in [0, 1], row 0 at the top.

    8-bit samples give `q / 255` and 16-bit `q / 65535`, with no gamma (the values a GL
    framebuffer holds); float images (EXR) are returned as stored. Grey and RGB images get
    alpha 1 (grey is copied to R, G, B). `srgb=True` applies `srgb_to_linear` to R, G, B (not
    to alpha). Missing files and files that are not images raise `ValueError`.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"image file {path} not found (or not a file)")
    with open(path, "rb") as f:
        data = f.read()
    hdr = png_header(data)
    try:
        if hdr is not None and hdr["bit_depth"] == 16:
            # (Pillow reads 16-bit PNGs as 8-bit; interlaced ones too)
            a = decode_png16(data)
        else:
            with warnings.catch_warnings():
                # imageio tries every plugin on unknown data, and some warn while doing so.
                warnings.simplefilter("ignore")
                ext = os.path.splitext(path)[1].lower()
                # a PNG's tRNS chunk (a palette's or one grey/RGB value's transparency) is
                # its alpha, which imageio leaves out unless asked for RGBA
                kw = (dict(mode="RGBA") if hdr is not None and has_chunk(data, b"tRNS")
                      else {})
                a = (_read_exr(data) if ext == ".exr" else
                     np.asarray(iio.imread(data, extension=ext or None, **kw)))
    except Exception as err:  # imageio/Pillow raise many exception types for bad data
        raise ValueError(f"{path} is not a readable image ({type(err).__name__}: {err})") from None
    if a.ndim == 4:
        raise ValueError(f"{path}: has {a.shape[0]} frames; give a single-frame image")
    if a.dtype == np.uint8:
        x = a.astype(np.float64) / 255.0
    elif a.dtype == np.uint16:
        x = a.astype(np.float64) / 65535.0
    elif a.dtype == np.bool_:
        x = a.astype(np.float64)
    elif np.issubdtype(a.dtype, np.floating):
        x = a.astype(np.float64)
    else:
        raise ValueError(f"{path}: unsupported sample type {a.dtype}; save it as 8- or 16-bit PNG")
    x = _to_rgba(x, path)
    if srgb:
        x = np.concatenate([srgb_to_linear(x[..., :3]), x[..., 3:]], -1)
    return x
