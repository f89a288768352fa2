"""A small 16-bit PNG codec (numpy + zlib), for what imageio's Pillow backend cannot do.

Pillow writes no 16-bit RGB / RGBA PNG and reads them as 8-bit, so 16-bit PNGs (bit depth 16,
colour types grey 0, RGB 2, grey+alpha 4, RGBA 6, not interlaced) are encoded and decoded here,
following the PNG specification (ISO/IEC 15948): big-endian samples, one filter byte per row.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

__all__ = ["PNG_SIGNATURE", "png_header", "encode_png16", "decode_png16"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}                   # colour type -> samples per pixel
_COLOUR_TYPE = {v: k for k, v in _CHANNELS.items()}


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
    """Samples (H, W, C) of a non-interlaced 8- or 16-bit grey / grey+alpha / RGB / RGBA PNG:
    uint16 for 16 bits, uint8 for 8 (raises ValueError otherwise)."""
    hdr = png_header(data)
    if hdr is None:
        raise ValueError("not a PNG file")
    depth = hdr["bit_depth"]
    if depth not in (8, 16) or hdr["colour_type"] not in _CHANNELS:
        raise ValueError(f"decode_png16 reads 8- and 16-bit grey/RGB/RGBA PNGs, got {hdr}")
    if hdr["interlace"]:
        raise ValueError("interlaced (Adam7) 16-bit PNGs are not supported; save it again "
                         "without interlacing")
    idat = b"".join(d for k, d in _chunks(data) if k == b"IDAT")
    h, w, c = hdr["height"], hdr["width"], _CHANNELS[hdr["colour_type"]]
    try:
        raw = np.frombuffer(zlib.decompress(idat), np.uint8)
    except zlib.error as err:
        raise ValueError(f"corrupt PNG: {err}") from None
    size = depth // 8
    stride = w * c * size
    if raw.size != h * (stride + 1):
        raise ValueError(f"corrupt PNG: {raw.size} bytes of pixel data for {w}x{h}x{c} samples")
    px = _unfilter(raw.reshape(h, stride + 1), h, stride, c * size)
    if depth == 8:
        return px.reshape(h, w, c)
    return px.view(">u2").reshape(h, w, c).astype(np.uint16)
