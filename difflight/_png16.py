"""A small 16-bit PNG codec (numpy + zlib), for what imageio's Pillow backend cannot do.

Pillow writes no 16-bit RGB / RGBA PNG and reads them as 8-bit, so 16-bit PNGs (bit depth 16,
colour types grey 0, RGB 2, grey+alpha 4, RGBA 6; decoded also Adam7-interlaced) are encoded
and decoded here, following the PNG specification (ISO/IEC 15948): big-endian samples, one
filter byte per row.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

__all__ = ["PNG_SIGNATURE", "png_header", "has_chunk", "encode_png16", "decode_png16"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}                   # colour type -> samples per pixel
_COLOUR_TYPE = {v: k for k, v in _CHANNELS.items()}
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2),
          (0, 1, 1, 2))                        # (x0, y0, dx, dy) of the seven passes


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_png16(img: np.ndarray) -> bytes:
    """PNG bytes of a uint16 (H, W) or (H, W, C) array, C in 1..4 (grey, grey+alpha, RGB, RGBA)."""
    a = np.asarray(img, np.uint16)
    if a.ndim == 2:
        a = a[..., None]
    h, w, c = a.shape
    header = struct.pack(">IIBBBBB", w, h, 16, _COLOUR_TYPE[c], 0, 0, 0)
    rows = np.ascontiguousarray(a.astype(">u2").reshape(h, w * c)).view(np.uint8)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()  # filter 0
    return (PNG_SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw, 6))
            + _chunk(b"IEND", b""))


def _chunks(data: bytes):
    pos = len(PNG_SIGNATURE)
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        yield kind, data[pos + 8:pos + 8 + length]
        pos += 12 + length


def has_chunk(data: bytes, kind: bytes) -> bool:
    """Whether PNG bytes hold a chunk of this kind (e.g. b"tRNS", transparency)."""
    return any(k == kind for k, _ in _chunks(data))


def png_header(data: bytes) -> dict | None:
    """IHDR fields of PNG bytes (width, height, bit_depth, colour_type, interlace), or None."""
    if not data.startswith(PNG_SIGNATURE) or len(data) < 33 or data[12:16] != b"IHDR":
        return None
    w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", data[16:29])
    return dict(width=w, height=h, bit_depth=depth, colour_type=ctype, interlace=interlace)


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _unfilter(raw: np.ndarray, h: int, stride: int, bpp: int) -> np.ndarray:
    out = np.zeros((h, stride), np.uint8)
    prev = np.zeros(stride, np.int64)
    for y in range(h):
        ftype = int(raw[y, 0])
        line = raw[y, 1:].astype(np.int64)
        if ftype == 0:
            cur = line
        elif ftype == 1:                                # Sub: running sum per byte lane
            cur = np.cumsum(line.reshape(-1, bpp), axis=0).reshape(-1) % 256
        elif ftype == 2:                                # Up
            cur = (line + prev) % 256
        elif ftype in (3, 4):                           # Average, Paeth: sequential per pixel
            cur = np.zeros(stride, np.int64)
            left = np.zeros(bpp, np.int64)
            up_left = np.zeros(bpp, np.int64)
            for x in range(0, stride, bpp):
                up = prev[x:x + bpp]
                pred = (left + up) // 2 if ftype == 3 else _paeth(left, up, up_left)
                left = (line[x:x + bpp] + pred) % 256
                cur[x:x + bpp] = left
                up_left = up
        else:
            raise ValueError(f"corrupt PNG: unknown filter type {ftype} in row {y}")
        out[y] = cur
        prev = cur
    return out


def decode_png16(data: bytes) -> np.ndarray:
    """Samples (H, W, C) of an 8- or 16-bit grey / grey+alpha / RGB / RGBA PNG, interlaced
    (Adam7) or not: uint16 for 16 bits, uint8 for 8 (raises ValueError otherwise). A grey or
    RGB image's tRNS value becomes an alpha channel (C + 1 samples)."""
    hdr = png_header(data)
    if hdr is None:
        raise ValueError("not a PNG file")
    depth = hdr["bit_depth"]
    if depth not in (8, 16) or hdr["colour_type"] not in _CHANNELS:
        raise ValueError(f"decode_png16 reads 8- and 16-bit grey/RGB/RGBA PNGs, got {hdr}")
    idat = b"".join(d for k, d in _chunks(data) if k == b"IDAT")
    h, w, c = hdr["height"], hdr["width"], _CHANNELS[hdr["colour_type"]]
    try:
        raw = np.frombuffer(zlib.decompress(idat), np.uint8)
    except zlib.error as err:
        raise ValueError(f"corrupt PNG: {err}") from None
    size = depth // 8
    # Adam7 interlacing: seven reduced images (each filtered on its own) on the grids below;
    # without it one image on the grid (0, 0, 1, 1)
    passes = _ADAM7 if hdr["interlace"] else ((0, 0, 1, 1),)
    out = np.zeros((h, w, c * size), np.uint8)
    pos = 0
    for x0, y0, dx, dy in passes:
        pw, ph = -(-(w - x0) // dx), -(-(h - y0) // dy)
        if pw <= 0 or ph <= 0:
            continue                               # an empty pass has no bytes at all
        stride = pw * c * size
        n = ph * (stride + 1)
        if raw.size < pos + n:
            raise ValueError(f"corrupt PNG: {raw.size} bytes of pixel data for {w}x{h}x{c} "
                             "samples")
        px = _unfilter(raw[pos:pos + n].reshape(ph, stride + 1), ph, stride, c * size)
        out[y0::dy, x0::dx] = px.reshape(ph, pw, c * size)
        pos += n
    if pos != raw.size:
        raise ValueError(f"corrupt PNG: {raw.size} bytes of pixel data for {w}x{h}x{c} samples")
    if depth == 8:
        img = out.reshape(h, w, c)
    else:
        img = out.reshape(h, w * c * 2).view(">u2").reshape(h, w, c).astype(np.uint16)
    return _with_trns(img, data, hdr["colour_type"])


def _with_trns(img: np.ndarray, data: bytes, ctype: int) -> np.ndarray:
    """Grey or RGB samples with a tRNS chunk (one grey or RGB value, 16 bits per sample, that
    is transparent) get an alpha channel: 0 where the pixel is that value, full elsewhere.
    Before, 16-bit images lost it: a target's masked-out background was fitted."""
    if ctype not in (0, 2):
        return img
    trns = next((d for k, d in _chunks(data) if k == b"tRNS"), None)
    n = 1 if ctype == 0 else 3
    if trns is None or len(trns) < 2 * n:
        return img
    key = np.asarray(struct.unpack(f">{n}H", trns[:2 * n]), img.dtype)
    opaque = np.iinfo(img.dtype).max
    alpha = np.where(np.all(img == key, axis=-1), 0, opaque).astype(img.dtype)
    return np.concatenate([img, alpha[..., None]], axis=-1)
