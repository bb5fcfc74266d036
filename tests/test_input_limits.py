"""The limits on names and image headers decided on their own: a lot id is a plain name (never a path), and an
image's size is read from its header (PNG, JPEG, TIFF, BMP, PGM/PPM) and refused above the pixel limit
before anything is decoded."""

from __future__ import annotations

import argparse
import struct

import numpy as np
import pytest

from cell.cli.argtypes import lot_id
from vision.imageio import (
    MAX_IMAGE_PIXELS,
    ImageReadError,
    check_image_header,
    encode_image,
    image_size_from_header,
)


@pytest.mark.parametrize("text", ["L1", "0", "lot-2026.12_a", "A" * 64, "a.b", "x-", "K_"])
def test_a_plain_lot_id_is_taken_as_it_is(text):
    assert lot_id(text) == text


@pytest.mark.parametrize(
    "text", ["", "../x", "a..b", "..", "a/b", "-x", ".x", "_x", "A" * 65, "a b", "a\\b", "lot\n", "é"]
)
def test_a_lot_id_that_could_be_a_path_or_is_too_long_is_refused_naming_the_rule(text):
    with pytest.raises(argparse.ArgumentTypeError) as info:
        lot_id(text)
    assert str(info.value) == (
        f"{text!r}: a lot id is 1-64 letters, digits, '.', '_' or '-', starting with a letter or digit"
    )


def _png(w: int, h: int) -> bytes:
    return (
        b"\x89PNG\r\n\x1a\n"
        + struct.pack(">I", 13)
        + b"IHDR"
        + struct.pack(">II", w, h)
        + b"\x08\x00\x00\x00\x00"
    )


def _jpeg(w: int, h: int, *, sof: int = 0xC0, before: bytes = b"") -> bytes:
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00" + b"\x00" * 9
    dht = b"\xff\xc4" + struct.pack(">H", 5) + b"\x00\x00\x00"  # a table (0xC4), not a frame
    frame = bytes([0xFF, sof]) + struct.pack(">HBHHB", 11, 8, h, w, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + before + app0 + dht + frame + b"\xff\xd9"


def _tiff(w: int, h: int, *, order: str = "<", short: bool = True) -> bytes:
    head = (b"II*\x00" if order == "<" else b"MM\x00*") + struct.pack(order + "I", 8)
    typ = 3 if short else 4
    value = (lambda v: struct.pack(order + "HH", v, 0)) if short else (lambda v: struct.pack(order + "I", v))
    entries = [
        struct.pack(order + "HHI", 254, 4, 1) + struct.pack(order + "I", 0),  # another tag first
        struct.pack(order + "HHI", 256, typ, 1) + value(w),
        struct.pack(order + "HHI", 257, typ, 1) + value(h),
    ]
    return head + struct.pack(order + "H", len(entries)) + b"".join(entries) + b"\x00" * 4


def _bmp(w: int, h: int) -> bytes:
    return b"BM" + b"\x00" * 16 + struct.pack("<ii", w, h) + b"\x00" * 28


@pytest.mark.parametrize(
    "data, size",
    [
        (_png(640, 480), (640, 480)),
        (_jpeg(2448, 2048), (2448, 2048)),
        (_jpeg(300, 200, sof=0xC2), (300, 200)),  # progressive
        (_jpeg(300, 200, sof=0xCF), (300, 200)),
        (_jpeg(30, 20, before=b"\xff\xff"), (30, 20)),  # a fill byte before a marker
        (_tiff(1000, 800), (1000, 800)),
        (_tiff(100, 70000, order=">", short=False), (100, 70000)),
        (_tiff(5, 7, order=">"), (5, 7)),
        (_bmp(640, -480), (640, 480)),  # a top-down bitmap has a negative height
        (b"P5\n# a comment\n640 480\n255\n", (640, 480)),
        (b"P2 12 # width\n 34\n", (12, 34)),
        (b"P6\n3 2\n255\n" + b"\x00" * 18, (3, 2)),
        (b"P5#right after the magic number\n3 2\n255\n", (3, 2)),
        (b"P5 7 # a comment # with a hash\n 9\n", (7, 9)),
    ],
)
def test_the_size_is_read_from_every_header(data, size):
    assert tuple(image_size_from_header(data)) == size
    assert check_image_header(data, "img") == size


def test_headers_of_files_written_here_are_read_too(tmp_path):
    img = np.zeros((37, 53), np.uint8)
    for ext in (".png", ".tif", ".bmp", ".jpg", ".pgm"):
        assert tuple(image_size_from_header(encode_image(img, ext))) == (53, 37), ext


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"GIF89a\x01\x00\x01\x00",
        _png(640, 480)[:20],  # cut short
        b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDX" + struct.pack(">II", 6, 4),
        b"\xff\xd8\xff\xe0",  # a JPEG cut in its first marker
        b"\xff\xd8" + b"\x00" * 20,  # no marker where one must be
        b"\xff\xd8\xff\xc4\x00\x05\x00\x00\x00\xff\xd9" + b"\x00" * 8,  # no frame header at all
        _tiff(10, 10)[:30],  # cut in its directory
        b"II*\x00"
        + struct.pack("<I", 8)
        + struct.pack("<H", 1)
        + struct.pack("<HHI", 256, 3, 1)
        + b"\x0a\x00\x00\x00",
        b"BM" + b"\x00" * 10,
        b"P5\n640 x\n",
        b"P5\n640\n",
        b"P7\n3 2\n",
        b"Pa\n3 2\n",
        b"PX\n3 2\n",
    ],
)
def test_an_unreadable_or_cut_header_is_refused_by_name(data):
    assert image_size_from_header(data) is None
    with pytest.raises(ImageReadError, match=r"^shot\.png: not a readable image"):
        check_image_header(data, "shot.png")


def test_the_pixel_limit_is_checked_before_decoding():
    w = 10_000
    h = MAX_IMAGE_PIXELS // w
    assert check_image_header(_png(w, h), "a") == (w, h)  # at the limit
    with pytest.raises(ImageReadError) as info:
        check_image_header(_png(w, h + 1), "big.png")
    assert str(info.value) == (
        f"big.png: {w} x {h + 1} = {w * (h + 1)} pixels, more than the limit of {MAX_IMAGE_PIXELS}; not decoded"
    )
    with pytest.raises(ImageReadError, match=r"^huge\.jpg: 20000 x 20000 = 400000000 pixels"):
        check_image_header(_jpeg(20000, 20000), "huge.jpg")
    for w, h in ((0, 10), (10, 0), (0, 0)):
        with pytest.raises(ImageReadError) as info:
            check_image_header(_png(w, h), "empty.png")
        assert str(info.value) == f"empty.png: image header gives {w} x {h} pixels"
    with pytest.raises(ImageReadError, match="gives 1 x 0 pixels"):
        check_image_header(_bmp(1, 0), "flat.bmp")


def test_a_pnm_header_is_read_within_its_first_4096_bytes():
    def header(comment_bytes: int) -> bytes:
        return b"P5\n#" + b"c" * comment_bytes + b"\n3 2\n255\n"

    fits = 4096 - len(b"P5\n#" + b"\n3 2")  # the height's digit is the 4096th byte
    assert header(fits)[4095:4096] == b"2"
    assert image_size_from_header(header(fits)) == (3, 2)
    assert image_size_from_header(header(fits + 1)) is None


def test_a_one_pixel_line_is_an_image_and_a_width_past_2_31_is_over_the_limit():
    assert check_image_header(_png(1, 5), "col.png") == (1, 5)
    assert check_image_header(_png(5, 1), "row.png") == (5, 1)
    assert check_image_header(_png(1, 1), "dot.png") == (1, 1)
    with pytest.raises(ImageReadError, match=r"^wide\.png: 2147483648 x 1 = 2147483648 pixels, more than"):
        check_image_header(_png(2**31, 1), "wide.png")
