"""Reading and writing images with one-line errors for anything a user can get wrong."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from labflow.errors import UsageError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def read_image(path: str | Path) -> np.ndarray:
    """An image file as HxWx3 BGR uint8 (grey and 16-bit files are converted)."""
    import cv2

    p = Path(path)
    if not p.exists():
        raise UsageError(f"no such image: '{p}'")
    if p.is_dir():
        raise UsageError(f"'{p}' is a directory, not an image")
    data = np.fromfile(p, np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise UsageError(f"'{p}' is not an image OpenCV can read")
    return as_bgr8(image, str(p))


def as_bgr8(image: np.ndarray, what: str = "image") -> np.ndarray:
    """Any 2-D grey, BGR or BGRA array (uint8 or uint16) as C-contiguous BGR uint8."""
    import cv2

    a = np.asarray(image)
    if a.dtype == np.uint16:
        a = (a >> 8).astype(np.uint8)
    elif a.dtype != np.uint8:
        raise UsageError(f"{what}: expected 8- or 16-bit pixels, not {a.dtype}")
    if a.ndim == 2:
        a = cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = cv2.cvtColor(a, cv2.COLOR_BGRA2BGR)
    elif not (a.ndim == 3 and a.shape[2] == 3):
        raise UsageError(f"{what}: expected a grey or colour image, not shape {a.shape}")
    if min(a.shape[:2]) < 16:
        raise UsageError(f"{what}: {a.shape[1]}x{a.shape[0]} px is too small to segment")
    return np.ascontiguousarray(a)


def output_path(path: str | Path, what: str, suffixes: tuple[str, ...] = (".png",)) -> Path:
    """Check a path can be written (suffix, existing parent) before any work is done."""
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise UsageError(f"{what} '{p}' must end in {' or '.join(suffixes)}")
    if not p.parent.is_dir():
        raise UsageError(f"cannot write {what} '{p}': no directory '{p.parent}'")
    if p.is_dir():
        raise UsageError(f"cannot write {what} '{p}': it is a directory")
    return p


def write_png(path: str | Path, image: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise UsageError(f"cannot encode '{path}' as PNG")
    try:
        Path(path).write_bytes(buf.tobytes())
    except OSError as exc:
        raise UsageError(f"cannot write '{path}': {exc.strerror}") from None
