"""Writing one tile: PNG (with alpha where some pixels are invalid), JPEG or lossless WebP, renamed into place."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import DatasetError
from ..tables.atomic import atomic_path

FORMATS = {"png": ".png", "jpg": ".jpg", "webp": ".webp"}
SATELLITE_DIR = "satellite"


@dataclass(frozen=True)
class TileEncoder:
    """A run's encoding settings, as plain data a worker can be sent; called on (path, rgb, alpha)."""

    fmt: str = "png"
    png_compression: int = 1
    jpeg_quality: int = 92
    min_valid: float = 0.0  # tiles with a smaller valid fraction are not written
    folder: str = SATELLITE_DIR

    @property
    def ext(self) -> str:
        """The tile files' extension, without the dot."""
        return FORMATS[self.fmt].lstrip(".")

    def __call__(self, path: Path, rgb: np.ndarray, alpha: np.ndarray | None) -> int:
        """Encode one tile to ``path`` through a temporary file and a rename.

        Args:
            path: the tile's file.
            rgb: (T, T, 3) uint8.
            alpha: (T, T) valid fraction per pixel, or None when every pixel is valid.

        Returns:
            The file's size in bytes.

        Raises:
            DatasetError: OpenCV could not encode it.
        """
        bgr = rgb[..., ::-1]
        full = alpha is None or bool(alpha.min() >= 1.0 - 1e-6)
        if self.fmt != "jpg" and not full:
            a = np.clip(alpha * 255 + 0.5, 0, 255).astype(np.uint8)
            img = np.dstack([bgr, a])
        else:
            img = np.ascontiguousarray(bgr)
        if self.fmt == "png":
            # zlib level 1 with the SUB filter: ~40% faster than OpenCV's adaptive
            # filters at about the same size on aerial imagery (benchmarks/bench_tile.py)
            params = [cv2.IMWRITE_PNG_COMPRESSION, self.png_compression, cv2.IMWRITE_PNG_FILTER,
                      cv2.IMWRITE_PNG_FILTER_SUB]
        elif self.fmt == "jpg":
            params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
        else:
            params = [cv2.IMWRITE_WEBP_QUALITY, 101]  # > 100: lossless
        with atomic_path(path) as tmp:
            if not cv2.imwrite(str(tmp), img, params):
                raise DatasetError(f"{path}: OpenCV could not encode the tile")
            return tmp.stat().st_size
