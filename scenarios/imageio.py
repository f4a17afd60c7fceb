"""Decoding and validating the two images of a pair, so every reader converts bit depth,
channel order and channel count the same way (OpenCV decodes; IMREAD_UNCHANGED keeps 16 bits)."""
from __future__ import annotations

import os

from pathlib import Path

import cv2
import numpy as np

from scenarios.errors import DataError

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def read_raw(path: Path) -> np.ndarray:
    """Decode a file as stored (any depth, any channel count); DataError if missing/unreadable."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"missing image: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise DataError(f"unreadable or corrupt image: {path}")
    return img


def to_uint8(img: np.ndarray, bits: int, path: Path) -> np.ndarray:
    """Scale a ``bits``-deep image to 8 bits by dropping the low bits (12-bit >> 4, 10-bit >> 2).

    The depth is declared by the dataset, not guessed from the maximum, so a dark 12-bit frame
    is not mistaken for a 10-bit one."""
    if img.dtype == np.uint8:
        return img
    if img.dtype != np.uint16:
        raise DataError(f"unsupported pixel type {img.dtype} (want uint8/uint16): {path}")
    shift = max(bits - 8, 0)
    return np.clip(img >> shift, 0, 255).astype(np.uint8)


def load_rgb(path: Path, bits: int = 8) -> np.ndarray:
    """HxWx3 uint8 in RGB order (grey files are replicated, alpha is dropped)."""
    img = to_uint8(read_raw(path), bits, path)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    conversions = {3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}
    if img.ndim != 3 or img.shape[2] not in conversions:
        raise DataError(f"unexpected image shape {img.shape} for an RGB image: {path}")
    return cv2.cvtColor(img, conversions[img.shape[2]])


def load_x(path: Path, bits: int = 8) -> np.ndarray:
    """HxW uint8, one channel. Files stored as 3-channel grey (R=G=B) become one channel; the
    BT.601 weights sum to one, so for R=G=B the result equals the stored value exactly."""
    img = to_uint8(read_raw(path), bits, path)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        return img
    conversions = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}
    if img.ndim != 3 or img.shape[2] not in conversions:
        raise DataError(f"unexpected image shape {img.shape} for an X image: {path}")
    return cv2.cvtColor(img, conversions[img.shape[2]])


def load_pair(rgb_path: Path, x_path: Path, rgb_bits: int = 8, x_bits: int = 8):
    """(rgb, x) decoded and checked to be co-registered (same height and width)."""
    rgb = load_rgb(rgb_path, rgb_bits)
    x = load_x(x_path, x_bits)
    if rgb.shape[:2] != x.shape[:2]:
        raise DataError(
            f"size mismatch: {rgb_path} is {rgb.shape[1]}x{rgb.shape[0]} but "
            f"{x_path} is {x.shape[1]}x{x.shape[0]}"
        )
    return rgb, x


def find_image(folder: Path, stem: str) -> Path | None:
    """The file NAME.<ext> in folder for the first known image extension, else None."""
    for ext in IMAGE_EXTS:
        for cand in (folder / f"{stem}{ext}", folder / f"{stem}{ext.upper()}"):
            if cand.is_file():
                return cand
    return None


def list_images(folder: Path) -> dict[str, Path]:
    """stem -> path of every image file in folder (sorted by name)."""
    out: dict[str, Path] = {}
    for p in sorted(Path(folder).iterdir()):
        if p.is_file() and p.suffix.lower() in IMAGE_EXTS:
            out.setdefault(p.stem, p)
    return out


def inside(base: Path, rel: str, source: Path, root: Path | None = None) -> Path:
    """``base / rel``, refused unless it stays inside the dataset ``root`` (default ``base``): a
    label file names images of its own dataset, never an absolute path, a ``..`` way out or a
    symlink out of it."""
    root = Path(root or base)
    if not rel or Path(rel).is_absolute():
        raise DataError(f"{source}: image file name {rel[:80]!r} must be a path relative to {base}")
    try:
        unusable = "\0" in rel or any(len(os.fsencode(part)) > 255 for part in Path(rel).parts)
    except UnicodeError:  # a lone surrogate: valid JSON, no file name
        unusable = True
    if unusable:  # what no file system names
        raise DataError(f"{source}: image file name {rel[:80]!r} is not a usable file name")
    full = Path(base) / rel
    try:
        full.resolve().relative_to(root.resolve())
    except ValueError:
        raise DataError(f"{source}: image file name {rel[:80]!r} leads outside {root}") from None
    except OSError as e:  # a path too long in all, a loop of links
        raise DataError(f"{source}: image file name {rel[:80]!r} cannot be looked up ({e.strerror})") from None
    return full
