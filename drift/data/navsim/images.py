"""CAM_F0 JPEGs of the history frames → the cache's (4, H, W, 3) uint8 frames (navsim.md §1.5).

Decoding and encoding use OpenCV (libjpeg-turbo). A nuPlan frame is 1920 × 1080; ``crop_rows``
rows are cut at the top and at the bottom first (Drive-JEPA crops 28, methods.md §4), then the
frame is resized with area averaging to the cache's size unless it already has it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from drift.data.navsim.formats import NUPLAN_IMAGE_SIZE
from drift.errors import CacheError

JPEG_QUALITY = 95  # export: high quality, no chroma subsampling (4:4:4)


def frame_size(image_width: int, image_height: int = 0, crop_rows: int = 0) -> tuple[int, int]:
    """(W, H) of the cache's frames: ``image_height`` if set, else nuPlan's aspect after the crop."""
    if image_height > 0:
        return image_width, image_height
    w, h = NUPLAN_IMAGE_SIZE
    return image_width, int(round(image_width * (h - 2 * crop_rows) / w))


def read_jpeg(path: Path, size: tuple[int, int], crop_rows: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 RGB frame of one JPEG at the cache's ``size`` (W, H)."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise CacheError(f"{path}: camera JPEG missing") from None
    except OSError as exc:
        raise CacheError(f"{path}: camera JPEG unreadable ({exc.strerror})") from None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if len(data) else None
    if image is None:
        raise CacheError(f"{path}: not a decodable JPEG (truncated or corrupt)")
    if crop_rows:
        if image.shape[0] <= 2 * crop_rows:
            raise CacheError(f"{path}: {image.shape[0]} rows, cannot crop {crop_rows} per side")
        image = image[crop_rows:-crop_rows]
    if (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(image[:, :, ::-1])  # BGR → RGB


def write_jpeg(path: Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB frame as JPEG, atomically."""
    from drift.data.atomic import atomic_write_bytes

    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    ok, encoded = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), params)
    if not ok:
        raise CacheError(f"{path}: JPEG encoding failed")
    atomic_write_bytes(path, encoded.tobytes())
