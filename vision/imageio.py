"""Reading and writing images with errors that name the file.

Camera frames are Mono8; files from the field are often grey stored as RGB (three identical channels), so
``read_gray`` accepts both and refuses real colour images rather than silently mixing channels.
"""

from __future__ import annotations

import os
import struct
import tempfile
from pathlib import Path

import cv2
import numpy as np

from vision.errors import ImageReadError, VisionInputError

#: File types images are written as (by extension); what ``encode_image`` accepts.
IMAGE_WRITE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm")
#: Most pixels an image file may have to be decoded. The cameras give 5 Mpx; 50 Mpx is a 7000 x 7000 scan.
#: A 20000 x 20000 PNG (a few kB compressed) would otherwise decode to 400 MB per channel, in tens of s.
MAX_IMAGE_PIXELS = 50_000_000
#: Largest image file read (bytes): a 50 Mpx 16-bit TIFF is 100 MB.
MAX_IMAGE_BYTES = 128 * 1024 * 1024


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the first SOF marker of a JPEG."""
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
        i += 2 + length
    return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the first IFD of a TIFF (tags 256 ImageWidth and 257 ImageLength)."""
    order = "<" if data[:2] == b"II" else ">"
    try:
        (ifd,) = struct.unpack(order + "I", data[4:8])
        (count,) = struct.unpack(order + "H", data[ifd : ifd + 2])
        dims: dict[int, int] = {}
        for k in range(count):
            e = ifd + 2 + 12 * k
            tag, typ = struct.unpack(order + "HH", data[e : e + 4])
            if tag in (256, 257):
                fmt = order + ("H" if typ == 3 else "I")
                dims[tag] = struct.unpack(fmt, data[e + 8 : e + 8 + struct.calcsize(fmt)])[0]
    except struct.error:
        return None
    return (dims[256], dims[257]) if len(dims) == 2 else None


def _pnm_size(data: bytes) -> tuple[int, int] | None:
    fields: list[int] = []
    for line in data[2:4096].split(b"\n"):
        line = line.split(b"#", 1)[0]
        for word in line.split():
            if not word.isdigit():
                return None
            fields.append(int(word))
            if len(fields) == 2:
                return fields[0], fields[1]
    return None


def image_size_from_header(data: bytes) -> tuple[int, int] | None:
    """(width, height) read from the header of a PNG, JPEG, TIFF, BMP or PGM/PPM file, without decoding;
    None when the format is none of these or the header is cut short."""
    try:
        if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
            return struct.unpack(">II", data[16:24])
        if data[:2] == b"\xff\xd8":
            return _jpeg_size(data)
        if data[:4] in (b"II*\x00", b"MM\x00*"):
            return _tiff_size(data)
        if data[:2] == b"BM":
            w, h = struct.unpack("<ii", data[18:26])
            return abs(w), abs(h)
        if data[:1] == b"P" and data[1:2] in b"123456":
            return _pnm_size(data)
    except struct.error:
        return None
    return None


def check_image_header(data: bytes, where: str) -> tuple[int, int]:
    """Refuse an image whose header is unreadable or whose pixel count exceeds MAX_IMAGE_PIXELS, before
    any decoding. Returns (width, height)."""
    size = image_size_from_header(data)
    if size is None:
        raise ImageReadError(f"{where}: not a readable image (PNG, JPEG, TIFF, BMP, PGM/PPM)")
    w, h = size
    if w <= 0 or h <= 0:
        raise ImageReadError(f"{where}: image header gives {w} x {h} pixels")
    if w * h > MAX_IMAGE_PIXELS:
        raise ImageReadError(
            f"{where}: {w} x {h} = {w * h} pixels, more than the limit of {MAX_IMAGE_PIXELS}; not decoded"
        )
    return w, h


def read_gray(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as a 2-D uint8 array (rows x columns).

    Raises ``ImageReadError`` naming the path when the file is missing, not an image, colour, or has more
    than ``MAX_IMAGE_PIXELS`` pixels by its header (checked before decoding).
    16-bit files are scaled to 8 bits (the vision works on Mono8, like the cameras' default format).
    """
    p = Path(path)
    if not p.exists():
        raise ImageReadError(f"{p}: no such image file")
    if not p.is_file():
        raise ImageReadError(f"{p}: not a file")
    with open(p, "rb") as fh:
        raw = fh.read(MAX_IMAGE_BYTES + 1)
    if not raw:
        raise ImageReadError(f"{p}: empty file")
    if len(raw) > MAX_IMAGE_BYTES:
        raise ImageReadError(f"{p}: larger than {MAX_IMAGE_BYTES // (1024 * 1024)} MiB; not decoded")
    return decode_gray(raw, str(p))


def decode_gray(raw: bytes, where: str) -> np.ndarray:
    """The bytes of an image file as a 2-D uint8 array: the header checked first (format, pixel count), then
    decoded; ImageReadError naming ``where`` otherwise."""
    check_image_header(raw, where)
    img = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageReadError(f"{where}: not a readable image (PNG, JPEG, TIFF, BMP ...)")
    return as_gray(img, where=where)


def as_gray(img: np.ndarray, *, where: str = "image") -> np.ndarray:
    """Return ``img`` as 2-D uint8; grey-as-RGB(A) is reduced to one channel, true colour is refused."""
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if img.shape[2] == 3:
            c0 = img[:, :, 0]
            if not (np.array_equal(c0, img[:, :, 1]) and np.array_equal(c0, img[:, :, 2])):
                # A colour camera image would need a defined conversion; the cell's cameras are monochrome.
                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            else:
                img = c0
        elif img.shape[2] == 1:
            img = img[:, :, 0]
        else:
            raise VisionInputError(f"{where}: unsupported channel count {img.shape[2]}")
    if img.ndim != 2:
        raise VisionInputError(f"{where}: expected a 2-D grey image, got shape {img.shape}")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8) if img.max() > 4095 else (img >> 4).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise VisionInputError(f"{where}: unsupported pixel type {img.dtype}")
    return np.ascontiguousarray(img)


def encode_image(image: np.ndarray, ext: str = ".png") -> bytes:
    """The bytes of ``image`` encoded as ``ext`` (one of IMAGE_WRITE_SUFFIXES)."""
    if ext.lower() not in IMAGE_WRITE_SUFFIXES:
        raise VisionInputError(
            f"cannot write images as {ext!r}: use one of {', '.join(IMAGE_WRITE_SUFFIXES)}"
        )
    ok, buf = cv2.imencode(ext, image)
    if not ok:
        raise VisionInputError(f"cannot encode a {image.dtype} {image.shape} image as {ext}")
    return buf.tobytes()


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + rename), mode 0644."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=p.suffix, dir=str(p.parent))
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; an image is for everyone who may read the folder
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def write_image_atomic(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Encode ``image`` by the file's extension and write it atomically (temp file + rename)."""
    p = Path(path)
    try:
        data = encode_image(image, p.suffix.lower() or ".png")
    except VisionInputError as exc:
        raise VisionInputError(f"{p}: {exc}") from None
    return write_bytes_atomic(p, data)
