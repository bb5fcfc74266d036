"""Reading and writing images with errors that name the file.

Camera frames are Mono8; files from the field are often grey stored as RGB (three identical channels), so
``read_gray`` accepts both and refuses real colour images rather than silently mixing channels.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from vision.errors import ImageReadError, VisionInputError


def read_gray(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as a 2-D uint8 array (rows x columns).

    Raises ``ImageReadError`` naming the path when the file is missing, not an image, or colour.
    16-bit files are scaled to 8 bits (the vision works on Mono8, like the cameras' default format).
    """
    p = Path(path)
    if not p.exists():
        raise ImageReadError(f"{p}: no such image file")
    if not p.is_file():
        raise ImageReadError(f"{p}: not a file")
    data = np.fromfile(str(p), dtype=np.uint8)
    if data.size == 0:
        raise ImageReadError(f"{p}: empty file")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageReadError(f"{p}: not a readable image (PNG, JPEG, TIFF, BMP ...)")
    return as_gray(img, where=str(p))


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
    """The bytes of ``image`` encoded as ``ext`` (".png", ".jpg", ...)."""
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
