"""save_image / load_image: GL's float -> 8-bit conversion (checked against Mesa), 16-bit PNG,
grey/RGB promotion, sRGB decoding, atomic writes and bad input."""

import io
import struct
import warnings
import zlib

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image

import difflight as dl
from difflight._image_io import linear_to_srgb, quantize, srgb_to_linear
from difflight._png16 import decode_png16, encode_png16


def test_quantize_is_clamp_then_round():
    x = np.array([-0.5, 0.0, 0.4 / 255, 0.6 / 255, 0.5, 254.4 / 255, 254.6 / 255, 1.0, 1.5])
    np.testing.assert_array_equal(quantize(x, 8), [0, 0, 0, 1, 128, 254, 255, 255, 255])
    np.testing.assert_array_equal(quantize(x, 16)[[0, 4, 7, 8]], [0, 32768, 65535, 65535])
    # Every level survives a round trip.
    levels = np.arange(256) / 255
    np.testing.assert_array_equal(quantize(levels, 8), np.arange(256))
    assert quantize(np.float32(0.5), 8).dtype == np.uint8


def _read_pixel(GL):
    raw = GL.glReadPixels(1, 1, 1, 1, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE)
    return np.frombuffer(raw, np.uint8)[0]


@pytest.mark.mesa
def test_8bit_conversion_equals_mesa():
    # Mesa's framebuffer conversion (glClear with glClearColor, and a drawn triangle with
    # glColor, read back with glReadPixels(GL_UNSIGNED_BYTE)) against quantize on float32.
    import mesa_reference

    assert mesa_reference.available(), mesa_reference.unavailable_reason()
    mesa_reference._context(4, 4)
    GL = mesa_reference._state["gl"]
    rng = np.random.default_rng(5)
    vals = np.concatenate([(np.arange(0, 256, 3) + 0.5) / 255, rng.random(150),
                           [-0.25, 0.0, 1.0, 1.25]]).astype(np.float32)
    GL.glDisable(GL.GL_LIGHTING)
    GL.glDisable(GL.GL_DEPTH_TEST)
    GL.glDisable(GL.GL_CULL_FACE)
    for mode in (GL.GL_PROJECTION, GL.GL_MODELVIEW):
        GL.glMatrixMode(mode)
        GL.glLoadIdentity()
    cleared, drawn = [], []
    for v in vals.tolist():
        GL.glClearColor(v, v, v, 1.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT)
        GL.glFinish()
        cleared.append(_read_pixel(GL))
        GL.glColor4f(v, v, v, 1.0)
        GL.glBegin(GL.GL_TRIANGLES)
        for x, y in ((-1, -1), (3, -1), (-1, 3)):
            GL.glVertex2f(x, y)
        GL.glEnd()
        GL.glFinish()
        drawn.append(_read_pixel(GL))
    np.testing.assert_array_equal(cleared, quantize(vals, 8))
    np.testing.assert_array_equal(drawn, quantize(vals, 8))


def test_save_8bit_png_row_zero_on_top(tmp_path):
    img = np.zeros((3, 5, 4))
    img[0, :, 0] = 1.0                                # top row red
    img[..., 3] = 1.0
    img[2, 4] = [0.2, 0.4, 0.6, 0.8]
    p = tmp_path / "a.png"
    dl.save_image(p, img)
    raw = np.asarray(Image.open(p))
    assert raw.dtype == np.uint8 and raw.shape == (3, 5, 4)
    np.testing.assert_array_equal(raw[0, 0], [255, 0, 0, 255])
    np.testing.assert_array_equal(raw[2, 4], [51, 102, 153, 204])
    back = dl.load_image(p)
    np.testing.assert_array_equal(back, quantize(img, 8) / 255.0)


def test_16bit_png_round_trip_and_pillow_agrees(tmp_path):
    rng = np.random.default_rng(6)
    img = rng.random((7, 9, 4))
    p = tmp_path / "a16.png"
    dl.save_image(p, img, bits=16)
    np.testing.assert_array_equal(dl.load_image(p), quantize(img, 16) / 65535.0)
    # Pillow reads 16-bit RGBA as 8-bit (the high byte): an independent decoder of our file.
    np.testing.assert_array_equal(np.asarray(Image.open(p)), quantize(img, 16) >> 8)
    # 16-bit grey: Pillow reads it at full precision.
    g = rng.random((4, 6))
    dl.save_image(tmp_path / "g16.png", g, bits=16)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "g16.png")), quantize(g, 16))
    back = dl.load_image(tmp_path / "g16.png")
    np.testing.assert_array_equal(back[..., 0], quantize(g, 16) / 65535.0)
    np.testing.assert_array_equal(back[..., 3], 1.0)


def test_load_16bit_grey_written_by_pillow(tmp_path):
    q = (np.arange(24).reshape(4, 6) * 2731).astype(np.uint16)
    Image.fromarray(q).save(tmp_path / "p.png")                 # mode I;16
    back = dl.load_image(tmp_path / "p.png")
    np.testing.assert_array_equal(back[..., 1], q / 65535.0)


_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2),
          (0, 1, 1, 2))


def _png_with_filters(q: np.ndarray, interlace: bool = False) -> bytes:
    """A 16-bit RGBA PNG whose rows use filter types 0, 1, 2, 3, 4 in turn (PNG spec, 9.2);
    `interlace`: Adam7, each pass's reduced image filtered on its own (spec, 8.2)."""
    h, w, c = q.shape
    subs = ([q[y0::dy, x0::dx] for x0, y0, dx, dy in _ADAM7] if interlace else [q])
    data = b"".join(_filtered(s) for s in subs if s.size)

    def chunk(kind, data):
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc

    ihdr = struct.pack(">IIBBBBB", w, h, 16, 6, 0, 0, int(interlace))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(data)) + chunk(b"IEND", b""))


def _filtered(q: np.ndarray) -> bytes:
    h, w, c = q.shape
    rows = q.astype(">u2").reshape(h, w * c).view(np.uint8).astype(np.int64)
    bpp = 2 * c
    out = []
    for y in range(h):
        ftype = y % 5
        cur = rows[y]
        up = rows[y - 1] if y else np.zeros_like(cur)
        left = np.r_[np.zeros(bpp, np.int64), cur[:-bpp]]
        upleft = np.r_[np.zeros(bpp, np.int64), up[:-bpp]]
        if ftype == 0:
            pred = 0
        elif ftype == 1:
            pred = left
        elif ftype == 2:
            pred = up
        elif ftype == 3:
            pred = (left + up) // 2
        else:
            p = left + up - upleft
            pa, pb, pc = abs(p - left), abs(p - up), abs(p - upleft)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
        out.append(bytes([ftype]) + ((cur - pred) % 256).astype(np.uint8).tobytes())
    return b"".join(out)


def test_png16_decoder_handles_every_filter(tmp_path):
    rng = np.random.default_rng(7)
    q = rng.integers(0, 65536, (10, 6, 4)).astype(np.uint16)
    data = _png_with_filters(q)
    np.testing.assert_array_equal(decode_png16(data), q)
    (tmp_path / "f.png").write_bytes(data)
    np.testing.assert_array_equal(dl.load_image(tmp_path / "f.png"), q / 65535.0)
    # 8-bit PNGs from Pillow (which filters its rows adaptively) decode as Pillow reads them.
    y, x = np.mgrid[0:20, 0:30]
    a = np.stack([x * 8, y * 12, (x * y) % 256, 255 - x], -1).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "PNG")
    np.testing.assert_array_equal(decode_png16(buf.getvalue()), a)
    np.testing.assert_array_equal(decode_png16(encode_png16(q)), q)


@pytest.mark.parametrize("size", [(10, 6), (1, 1), (3, 9), (17, 13)])
def test_interlaced_16bit_png_is_read_at_16_bits(tmp_path, size):
    """Adam7 16-bit PNGs went to Pillow, which read them as 8-bit ((q >> 8) / 255)."""
    q = np.random.default_rng(9).integers(0, 65536, size + (4,)).astype(np.uint16)
    (tmp_path / "i.png").write_bytes(_png_with_filters(q, interlace=True))
    np.testing.assert_array_equal(dl.load_image(tmp_path / "i.png"), q / 65535.0)


def test_palette_transparency_is_alpha(tmp_path):
    """A palette PNG's tRNS chunk is its alpha (imageio read such files as opaque RGB, so a
    target's transparent pixels were fitted)."""
    idx = np.arange(12, dtype=np.uint8).reshape(3, 4) % 3
    im = Image.fromarray(idx, "P")
    im.putpalette([255, 0, 0, 0, 255, 0, 0, 0, 255] + [0] * (768 - 9))
    im.save(tmp_path / "p.png", transparency=bytes([255, 0, 128]))
    a = dl.load_image(tmp_path / "p.png")
    np.testing.assert_array_equal(a[..., 3], np.choose(idx, [1.0, 0.0, 128 / 255]))
    np.testing.assert_array_equal(a[..., :3][idx == 2], [[0.0, 0.0, 1.0]] * 4)


@pytest.mark.parametrize("channels", [1, 3])
def test_a_16_bit_colours_transparency_is_alpha(tmp_path, channels):
    """tRNS in a 16-bit grey or RGB PNG names one transparent value (its decoder ignored it:
    a target's transparent background was fitted)."""
    from difflight._png16 import PNG_SIGNATURE, _chunk
    q = np.full((3, 4, channels), 40000, np.uint16)
    q[0, :] = 7
    q[2, 1] = 7
    q[1, 3, 0] = 8                       # one sample off the key: opaque
    png = encode_png16(q)
    assert png.startswith(PNG_SIGNATURE)
    trns = _chunk(b"tRNS", struct.pack(f">{channels}H", *[7] * channels))
    (tmp_path / "t.png").write_bytes(png[:33] + trns + png[33:])   # after IHDR
    a = dl.load_image(tmp_path / "t.png")
    want = np.ones((3, 4))
    want[0, :] = 0.0
    want[2, 1] = 0.0
    np.testing.assert_array_equal(a[..., 3], want)
    np.testing.assert_array_equal(a[..., 0], q[..., 0] / 65535.0)


@pytest.mark.parametrize("shape,mode", [((4, 5), "L"), ((4, 5, 2), "LA"), ((4, 5, 3), "RGB")])
def test_grey_and_rgb_promoted_to_rgba(tmp_path, shape, mode):
    rng = np.random.default_rng(8)
    q = rng.integers(0, 256, shape).astype(np.uint8)
    p = tmp_path / f"{mode}.png"
    Image.fromarray(q, mode).save(p)
    back = dl.load_image(p)
    assert back.shape == (4, 5, 4) and back.dtype == np.float64
    qq = q if q.ndim == 3 else q[..., None]
    if mode in ("L", "LA"):
        for k in range(3):
            np.testing.assert_array_equal(back[..., k], qq[..., 0] / 255.0)
    else:
        np.testing.assert_array_equal(back[..., :3], q / 255.0)
    want_alpha = qq[..., 1] / 255.0 if mode == "LA" else 1.0
    np.testing.assert_array_equal(back[..., 3], want_alpha)


def test_srgb_decoding(tmp_path):
    img = np.zeros((1, 4, 4))
    img[0, :, 0] = [0.0, 10 / 255, 128 / 255, 1.0]
    img[0, :, 3] = 128 / 255
    p = tmp_path / "s.png"
    dl.save_image(p, img)
    lin = dl.load_image(p, srgb=True)
    # IEC 61966-2-1: 10/255 is on the linear segment (/12.92); 128/255 -> 0.2158605.
    np.testing.assert_allclose(lin[0, :, 0], [0.0, 10 / 255 / 12.92, 0.21586050011389926, 1.0],
                               rtol=1e-12)
    np.testing.assert_array_equal(lin[0, :, 3], 128 / 255)                   # alpha as stored
    x = np.linspace(0, 1, 101)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)
    # The two pieces meet: continuous at the threshold.
    assert srgb_to_linear(0.04045) == pytest.approx(0.04045 / 12.92)
    assert srgb_to_linear(0.04045 + 1e-9) == pytest.approx(0.04045 / 12.92, rel=1e-6)


def test_exr_round_trip_or_clear_error(tmp_path):
    img = np.random.default_rng(9).random((3, 4, 4)).astype(np.float32) * 4.0    # HDR values
    p = tmp_path / "a.exr"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            iio.imwrite("<bytes>", img, extension=".exr")
        has_backend = True
    except Exception:
        has_backend = False
    if has_backend:           # the test extra installs one (OpenCV 4)
        dl.save_image(p, img)
        np.testing.assert_allclose(dl.load_image(p), img, rtol=1e-6)      # float, alpha kept
        rgb = img[..., :3] * 100.0                                          # beyond 1: HDR
        dl.save_image(p, rgb)
        back = dl.load_image(p)
        np.testing.assert_allclose(back[..., :3], rgb, rtol=1e-6)
        assert np.all(back[..., 3] == 1.0)
    else:
        fix = r"a\.exr: no imageio backend that handles EXR.*pip install"
        with pytest.raises(ValueError, match=fix):
            dl.save_image(p, img)
        assert not p.exists()


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        dl.load_image(tmp_path / "missing.png")
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(ValueError, match=r"text\.png is not a readable image"):
        dl.load_image(tmp_path / "text.png")
    good = tmp_path / "good.png"
    dl.save_image(good, np.ones((4, 4, 4)) * 0.5)
    (tmp_path / "cut.png").write_bytes(good.read_bytes()[:40])
    with pytest.raises(ValueError, match=r"cut\.png is not a readable image"):
        dl.load_image(tmp_path / "cut.png")
    with pytest.raises(ValueError, match="NaN or inf"):
        dl.save_image(tmp_path / "n.png", np.full((2, 2, 4), np.nan))
    with pytest.raises(ValueError, match=r"shape \(H, W\), \(H, W, 3\) or \(H, W, 4\)"):
        dl.save_image(tmp_path / "s.png", np.zeros((2, 2, 5)))
    with pytest.raises(ValueError, match="bits must be 8 or 16"):
        dl.save_image(tmp_path / "b.png", np.zeros((2, 2, 4)), bits=12)
    with pytest.raises(ValueError, match="16-bit images are written as PNG"):
        dl.save_image(tmp_path / "b.jpg", np.zeros((2, 2, 3)), bits=16)
    with pytest.raises(ValueError, match="does not exist"):
        dl.save_image(tmp_path / "no" / "dir.png", np.zeros((2, 2, 4)))
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cut.png", "good.png", "text.png"]


def test_writes_are_atomic(tmp_path, monkeypatch):
    p = tmp_path / "out.png"
    dl.save_image(p, np.full((2, 2, 4), 0.25))
    before = p.read_bytes()
    # A write that fails half-way (here: in os.replace) leaves the old file and no temporary.
    import difflight._atomic as atomic

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        dl.save_image(p, np.full((2, 2, 4), 0.75))
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert [x.name for x in tmp_path.iterdir()] == ["out.png"]
    dl.save_image(p, np.full((2, 2, 4), 0.75))
    np.testing.assert_array_equal(dl.load_image(p), np.full((2, 2, 4), 191 / 255))
