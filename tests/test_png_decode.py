"""The frames' fast PNG decoder (solver/image_prefetch.py) gives OpenCV's pixels, bit for bit, or steps aside.

``decode_grey8`` decodes only 8-bit grey, non-interlaced PNGs whose rows are filtered with None or
Sub (OpenCV's encoder writes Sub); for every other PNG, and for a damaged one, it returns None and
``decode_frame`` asks cv2.imdecode, so what a frame decodes to never depends on which decoder ran.
"""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest

from solver.image_prefetch import DECODE_FLAGS, decode_frame, decode_grey8


def _images() -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    noise = rng.integers(0, 256, (37, 53), dtype=np.uint8)                # odd sizes, every byte value
    y, x = np.mgrid[0:64, 0:300]
    board = (((x // 25 + y // 25) % 2) * 200 + 30 + rng.normal(0, 3, x.shape)).clip(0, 255).astype(np.uint8)
    return [noise, board, np.zeros((1, 1), np.uint8), np.full((5, 2), 255, np.uint8)]


def _opencv(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), DECODE_FLAGS)


@pytest.mark.parametrize("level", [0, 1, 9])
@pytest.mark.parametrize("name", ["NONE", "SUB"])
def test_sub_and_none_filtered_frames_decode_to_opencvs_pixels(level, name):
    """What the renderer's frames are (libpng chose Sub for every row of the rendered stations)."""
    for image in _images():
        data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, level,
                                            cv2.IMWRITE_PNG_FILTER, getattr(cv2, f"IMWRITE_PNG_FILTER_{name}")])[1]
        fast = decode_grey8(data.tobytes())
        assert fast is not None and fast.dtype == np.uint8 and fast.flags.c_contiguous
        assert np.array_equal(fast, _opencv(data.tobytes())) and np.array_equal(fast, image)


def test_opencvs_default_filters_decode_to_opencvs_pixels():
    """libpng's adaptive choice mixes Up, Average and Paeth rows in: those frames are OpenCV's to decode."""
    for image in _images():
        data = cv2.imencode(".png", image)[1].tobytes()
        assert np.array_equal(decode_frame(data), image)


@pytest.mark.parametrize("name", ["NONE", "SUB", "UP", "AVG", "PAETH"])
def test_every_filter_gives_opencvs_pixels_through_decode_frame(name):
    for image in _images():
        data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_FILTER, getattr(cv2, f"IMWRITE_PNG_FILTER_{name}")])[1]
        data = data.tobytes()
        assert np.array_equal(decode_frame(data), image)
        if name in ("NONE", "SUB"):
            assert decode_grey8(data) is not None


def _png(width: int, height: int, raw: bytes, depth: int = 8) -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")
    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([depth, 0, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def test_rows_mixing_none_and_sub_filters():
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (40, 31), dtype=np.uint8)
    filters = rng.integers(0, 2, 40).astype(np.uint8)
    rows = []
    for f, row in zip(filters, image):
        body = row if f == 0 else np.diff(row, prepend=np.uint8(0)).astype(np.uint8)   # Sub: byte minus left one
        rows.append(bytes([f]) + body.tobytes())
    data = _png(31, 40, b"".join(rows))
    assert np.array_equal(_opencv(data), image)
    assert np.array_equal(decode_grey8(data), image)


def test_what_it_does_not_decode_goes_to_opencv():
    image = _images()[1]
    wide = cv2.imencode(".png", image.astype(np.uint16) * 257)[1].tobytes()          # 16 bit
    assert decode_grey8(wide) is None and np.array_equal(decode_frame(wide), image.astype(np.uint16) * 257)
    colour = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))[1].tobytes()
    assert decode_grey8(colour) is None and np.array_equal(decode_frame(colour), image)
    assert decode_grey8(b"") is None and decode_grey8(b"not a png at all, not a png at all") is None


def test_a_damaged_frame_is_left_to_opencv():
    data = bytearray(cv2.imencode(".png", _images()[1])[1].tobytes())
    idat = data.index(b"IDAT")
    flipped = bytearray(data)
    flipped[idat + 40] ^= 0x10                                        # the chunk's CRC no longer matches
    assert decode_grey8(bytes(flipped)) is None
    assert decode_grey8(bytes(data[:len(data) // 2])) is None       # cut short: no IEND
    short = _png(10, 4, b"\x00" * 11 * 3)                           # a row short
    assert decode_grey8(short) is None
    long = _png(10, 4, b"\x00" * 11 * 5)                            # a row too many
    assert decode_grey8(long) is None
    bad_filter = _png(3, 1, b"\x07abc")
    assert decode_grey8(bad_filter) is None


def test_the_standard_librarys_zlib_decodes_the_same(monkeypatch):
    """ISA-L (``isal``) is optional: without it zlib inflates, to the same pixels."""
    import solver.image_prefetch as prefetch

    monkeypatch.setattr(prefetch, "_inflate", zlib)
    monkeypatch.setattr(prefetch, "_INFLATE_ERRORS", (zlib.error, ValueError, MemoryError))
    for image in _images():
        data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB])[1].tobytes()
        assert np.array_equal(decode_grey8(data), image)
    assert decode_grey8(_png(10, 4, b"\x00" * 11 * 3)) is None


def test_every_row_length_up_to_a_power_of_two_and_past_it():
    rng = np.random.default_rng(11)
    for width in [*range(1, 18), 255, 256, 257, 1280]:
        image = rng.integers(0, 256, (3, width), dtype=np.uint8)
        data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB])[1].tobytes()
        assert np.array_equal(decode_grey8(data), image), width


def test_a_header_claiming_more_than_the_data_can_hold_allocates_nothing():
    """Deflate expands at most about 1032:1, so a few bytes cannot be a 16384 x 16384 image (an all-black
    1280 x 1024 frame at zlib level 9 is 2,645 bytes, 496:1, and decodes here)."""
    data = _png(16384, 16384, b"\x00" * 100)
    assert decode_grey8(data) is None


def test_chunks_out_of_order_are_left_to_opencv():
    good = cv2.imencode(".png", _images()[1], [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB])[1].tobytes()
    assert decode_grey8(good) is not None

    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")
    ihdr, rest = good[:33], good[33:]
    assert decode_grey8(ihdr + good[8:33] + rest) is None                     # a second IHDR
    first_idat_end = 33 + 12 + int.from_bytes(rest[:4], "big")
    split = good[:first_idat_end] + chunk(b"tEXt", b"k\x00v") + good[first_idat_end:]
    if good[first_idat_end + 4:first_idat_end + 8] == b"IDAT":                 # more than one IDAT chunk
        assert decode_grey8(split) is None                                  # a text chunk between them
    texted = good[:33] + chunk(b"tEXt", b"k\x00v") + good[33:]
    assert np.array_equal(decode_grey8(texted), _opencv(texted))            # before the image data: fine
