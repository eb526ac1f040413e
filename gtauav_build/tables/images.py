"""Reading images safely: regular files only, sizes checked from the header before anything is decoded.

A FIFO or a device in place of an image would block a reader forever; a small
PNG whose header declares 20000 x 20000 pixels decodes to gigabytes. So every
image gtauav decodes is first checked here: the path must be a regular file
(links to one are fine), Pillow reads its size from the header (nothing
decoded), and the pixels a decode would hold must stay under
MAX_DECODED_PIXELS. A JPEG is decoded reduced (OpenCV decodes 1/2, 1/4 or 1/8
in the DCT) when the caller needs fewer pixels, so a 48 Mpx photo costs what a
6 Mpx one does; other formats are decoded whole.
"""

from __future__ import annotations

import os
import stat
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError, UsageError

MAX_DECODED_PIXELS = 150_000_000  # 450 MB as colour: above any drone camera (DJI's 48 Mpx), far below the RAM
REDUCTIONS = (8, 4, 2)
_FLAGS = {"colour": {1: "IMREAD_COLOR", 2: "IMREAD_REDUCED_COLOR_2", 4: "IMREAD_REDUCED_COLOR_4",
                     8: "IMREAD_REDUCED_COLOR_8"},
          "gray": {1: "IMREAD_GRAYSCALE", 2: "IMREAD_REDUCED_GRAYSCALE_2", 4: "IMREAD_REDUCED_GRAYSCALE_4",
                   8: "IMREAD_REDUCED_GRAYSCALE_8"}}


def imread_flag(mode: str, r: int) -> int:
    """OpenCV's imread flag for ``mode`` ('colour' or 'gray') decoded reduced by ``r`` (1, 2, 4 or 8)."""
    import cv2  # here, so that reading a table never loads OpenCV

    return getattr(cv2, _FLAGS[mode][r])


def require_regular(path: Path, what: str = "image") -> None:
    """An InputError unless ``path`` is a regular file (after links): never open a FIFO, socket or device."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise InputError(f"{path}: cannot read the {what} ({exc.strerror})") from None
    if not stat.S_ISREG(mode):
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a folder" if stat.S_ISDIR(mode) else "not a regular file"
        raise InputError(f"{path}: is {kind}, not an {what} file; put the {what} itself there")


MAX_DECLARED_RATIO = 1000  # declared pixel bytes per file byte: more than deflate reaches on anything but nodata
MIN_CHECKED_BYTES = 1 << 28  # rasters declaring less than 256 MB of pixels are read whatever their file


def check_declared_raster(path: Path, width: int, height: int, bands: int, itemsize: int, what: str = "raster",
                          fix: str = "crop it to the area you need (gdal_translate -projwin)") -> None:
    """Refuse a GeoTIFF (mosaic, DEM, DSM) whose header declares far more pixels than its bytes can hold: a
    forged header, or a sparse file that is mostly empty, whose downsampled read would visit millions of
    empty blocks (hours) and whose whole read would need terabytes.

    Args:
        path: the file (a VRT's pixels live in other files: not checked).
        width, height, bands, itemsize: what its header declares.
        what: the file's role, for the message.
        fix: what to do, appended to the message.

    Raises:
        UsageError: naming the file, the declared size, the file's size and ``fix``.
    """
    path = Path(path)
    if path.suffix.lower() == ".vrt" or not path.is_file():
        return
    declared = int(width) * int(height) * int(bands) * int(itemsize)
    size = path.stat().st_size
    if declared > MAX_DECLARED_RATIO * max(size, 1) and declared > MIN_CHECKED_BYTES:
        raise UsageError(f"{path}: this {what}'s header declares {width} x {height} pixels "
                         f"({declared / 1e9:.1f} GB) in a {size / 1e6:.1f} MB file, more than {MAX_DECLARED_RATIO}:1 "
                         f"that no real raster compresses to; it is forged, or mostly empty: {fix}")


def header_size(path: Path) -> tuple[int, int, str]:
    """(width, height, format) from the file's header, nothing decoded; an InputError for a file that is not
    a regular file or whose header is not an image's."""
    from PIL import Image, UnidentifiedImageError

    require_regular(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the bomb check is ours (check_decodable)
            with Image.open(path) as im:
                return im.size[0], im.size[1], str(im.format or "")
    except Image.DecompressionBombError as exc:
        raise InputError(f"{path}: its header declares too many pixels to decode ({exc})") from None
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as exc:
        raise InputError(f"{path}: not a readable image ({type(exc).__name__}: {exc})") from None


def reduction(size: tuple[int, int], fmt: str, min_side: int | None) -> int:
    """The JPEG DCT reduction to decode with.

    Args:
        size: (width, height) from the header.
        fmt: the format the header names ("jpeg", "png", ...).
        min_side: pixels the reader needs on the shorter side; None for every pixel.

    Returns:
        The largest of 8, 4, 2, 1 that keeps ``min_side`` pixels on the shorter side (1 for formats that decode
        whole, or when every pixel is needed).
    """
    if fmt != "JPEG" or not min_side:
        return 1
    return next((r for r in REDUCTIONS if min(size) / r >= min_side), 1)


def check_decodable(path: Path, size: tuple[int, int], fmt: str, r: int = 1) -> None:
    """Refuse an image whose decode would hold more than MAX_DECODED_PIXELS.

    Args:
        path: the image, for the error.
        size: (width, height) from :func:`header_size`.
        fmt: the format from :func:`header_size` (only a JPEG decodes reduced).
        r: the reduction the decode will use.

    Raises:
        InputError: naming the file, its size and what to do.
    """
    w, h = size
    r = r if fmt == "JPEG" else 1
    if (w // r) * (h // r) > MAX_DECODED_PIXELS:
        raise InputError(f"{path}: {w} x {h} pixels ({w * h / 1e6:.0f} Mpx) would decode to more than "
                         f"{MAX_DECODED_PIXELS / 1e6:.0f} Mpx; shrink it (or save it as JPEG, which decodes reduced)")


def read_image(path: Path, min_side: int | None = None, mode: str = "colour") -> np.ndarray:
    """Read an image safely: header first, bounded decode, one-line errors.

    Args:
        path: a regular image file.
        min_side: pixels the caller needs on the shorter side; a JPEG decodes reduced while it keeps them.
        mode: 'colour' (BGR) or 'grey'.

    Returns:
        uint8 array, (H, W, 3) BGR or (H, W).

    Raises:
        InputError: naming the file, for what is not a regular file, not an image, would decode to more than
            MAX_DECODED_PIXELS, or does not decode.
    """
    w, h, fmt = header_size(path)
    r = reduction((w, h), fmt, min_side)
    check_decodable(path, (w, h), fmt, r)
    import cv2

    img = cv2.imread(str(path), imread_flag(mode, r))
    if img is None:
        raise InputError(f"{path}: the image does not decode (truncated or corrupt)")
    return img
