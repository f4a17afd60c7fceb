"""Content-addressed files: ``blobs/ab/abcdef...<ext>`` named by the sha256 of their bytes.

Why content addressing: a name that is the hash makes a partial file detectable (re-hash on read),
makes duplicates free (same bytes, same name, stored once) and lets the database commit a row that
names a blob only after the file is whole: bytes go to a temporary file, are fsynced, then renamed
into place (rename is atomic on POSIX), so a crash leaves either no file or the whole file at the
final name, never a partial one.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import os
import time
import uuid
from pathlib import Path

import cv2
import numpy as np

from memory.errors import StoreError

TMP_DIR = "tmp"
STALE_TMP_S = 3600.0


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hash a file in chunks (bank files can be large)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                return h.hexdigest()
            h.update(b)


def normalize_ext(ext: str) -> str:
    ext = ext if ext.startswith(".") else "." + ext
    if not ext[1:].isalnum() or len(ext) > 16:
        raise StoreError(f"blob extension {ext!r}: must be short and alphanumeric")
    return ext.lower()


def fsync_dir(path: Path) -> None:
    """Make a rename durable (the directory entry itself must reach the disk)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path: str | Path, data: bytes, fsync: bool = True,
                 tmp_dir: str | Path | None = None, sync_dir: bool = True) -> None:
    """Write ``data`` to ``path`` via a temporary file (in ``tmp_dir``, default beside it),
    fsync, then rename: readers see the old file or the whole new one, never a part."""
    path = Path(path)
    tmp = (Path(tmp_dir) if tmp_dir is not None else path.parent) / \
        f".{path.name}.{uuid.uuid4().hex}.part"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if fsync and sync_dir:
        fsync_dir(path.parent)


def _create(path: Path) -> io.BufferedWriter:
    """A new file for writing; its folder is made only when missing (not a ``mkdir`` per blob
    on the frame loop)."""
    try:
        return open(path, "wb")
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        return open(path, "wb")


class BlobFiles:
    """The blob folder of one store. Knows files only; the database table is the store's job."""

    def __init__(self, root: str | Path, fsync: bool = True):
        self.root = Path(root)
        self.fsync = fsync

    def path(self, sha: str, ext: str) -> Path:
        return self.root / sha[:2] / f"{sha}{ext}"

    def put_many(self, items: list[tuple[bytes, str]]) -> list[tuple[str, bool]]:
        """Store blobs (a frame's images and tensors) in three passes: write every temporary
        file, fsync each, rename each into ``path``. The fsyncs then follow one another, where
        one file after another made each new file's creation wait on the last one's fsync
        (a journal commit on ext4). Returns (sha, written) per item, ``written`` False for a
        duplicate; a duplicate whose file is damaged (wrong size) is rewritten, so dedupe never
        keeps a partial file alive. The shard folders are left to ``sync_dirs``, before the
        rows naming the blobs commit."""
        out: list[tuple[str, bool]] = []
        todo: list[tuple[Path, bytes]] = []
        for data, ext in items:
            sha = sha256_bytes(data)
            final = self.path(sha, normalize_ext(ext))
            try:
                fresh = os.stat(final).st_size != len(data)
            except FileNotFoundError:
                fresh = True
            first = fresh and all(f != final for f, _ in todo)
            if first:
                todo.append((final, data))
            out.append((sha, first))
        tmps: list[tuple[Path, Path, io.BufferedWriter]] = []
        try:
            for final, data in todo:
                tmp = self.root / TMP_DIR / f".{final.name}.{uuid.uuid4().hex}.part"
                f = _create(tmp)
                tmps.append((tmp, final, f))
                f.write(data)
                f.flush()
            for _, _, f in tmps:
                if self.fsync:
                    os.fsync(f.fileno())
                f.close()
            for tmp, final, _ in tmps:
                try:
                    os.replace(tmp, final)
                except FileNotFoundError:  # the shard folder's first blob (or it was pruned)
                    final.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(tmp, final)
        except BaseException:
            for tmp, _, f in tmps:
                with contextlib.suppress(OSError):
                    f.close()
                tmp.unlink(missing_ok=True)
            raise
        return out

    def sync_dirs(self, shas: list[str]) -> None:
        """fsync the shard directories of freshly renamed blobs (once each)."""
        if self.fsync:
            for d in sorted({sha[:2] for sha in shas}):
                fsync_dir(self.root / d)

    def get(self, sha: str, ext: str, verify: bool = True) -> bytes:
        """The bytes of a blob; StoreError if the file is missing or its hash does not match."""
        p = self.path(sha, normalize_ext(ext))
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise StoreError(f"blob {sha[:12]} missing: {p}") from None
        if verify and sha256_bytes(data) != sha:
            raise StoreError(f"blob {sha[:12]} corrupt (sha256 mismatch): {p}")
        return data

    def clean_tmp(self, older_than_s: float = STALE_TMP_S) -> int:
        """Remove temporary files left by a crashed writer (old enough not to be in flight)."""
        tmpdir = self.root / TMP_DIR
        if not tmpdir.is_dir():
            return 0
        n, now = 0, time.time()
        for p in tmpdir.iterdir():
            try:
                if now - p.stat().st_mtime > older_than_s:
                    p.unlink()
                    n += 1
            except OSError:
                pass
        return n


# ----------------------------------------------------------------------------- codecs


# PNG row filters by name: "all" is libpng's adaptive choice per row (OpenCV's default)
PNG_FILTERS = {"all": cv2.IMWRITE_PNG_ALL_FILTERS, "fast": cv2.IMWRITE_PNG_FAST_FILTERS,
               "none": cv2.IMWRITE_PNG_FILTER_NONE, "sub": cv2.IMWRITE_PNG_FILTER_SUB,
               "up": cv2.IMWRITE_PNG_FILTER_UP, "avg": cv2.IMWRITE_PNG_FILTER_AVG,
               "paeth": cv2.IMWRITE_PNG_FILTER_PAETH}


def encode_png(img: np.ndarray, level: int = 1, rle: bool = True, row_filter: str = "all") -> bytes:
    """PNG bytes of an HxW or HxWx3 uint8 image (3 channels are taken as RGB order).

    ``rle``: zlib's RLE strategy; on 256 px camera frames (MSRS, LLVIP) it encoded ~15 % faster
    and ~10 % smaller than the default strategy at level 1. ``row_filter``: a name of
    ``PNG_FILTERS``; one fixed filter skips libpng's trial of all five per row (the store
    config says which it uses, docs/results/onnx.md why). Lossless either way."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise StoreError(f"image must be HxW or HxWx3 uint8, got {img.shape} {img.dtype}")
    if row_filter not in PNG_FILTERS:
        raise StoreError(f"png filter {row_filter!r}: choose from {', '.join(PNG_FILTERS)}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level), cv2.IMWRITE_PNG_FILTER, PNG_FILTERS[row_filter]]
    if rle:
        params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    ok, buf = cv2.imencode(".png", img, params)
    if not ok:
        raise StoreError(f"could not encode image {img.shape} as PNG")
    return buf.tobytes()


def decode_png(data: bytes, what: str = "image") -> np.ndarray:
    """Inverse of ``encode_png`` (RGB order back for 3 channels)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StoreError(f"{what}: not a decodable PNG")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


# (dtype.str, shape) -> the header np.save writes for it; bounded, shapes repeat frame after frame
_NPY_HEADERS: dict[tuple[str, tuple[int, ...]], bytes] = {}
_NPY_HEADERS_MAX = 256


def encode_npy(arr: np.ndarray, half: bool = False) -> bytes:
    """``.npy`` bytes; ``half`` stores floating arrays as float16 (feature caches).

    The bytes are np.save's: plain numeric dtypes reuse the header np.save wrote for the same
    dtype and shape the first time and append the raw data (np.save's own header parsing costs
    more than the data of a pooled vector)."""
    arr = np.asarray(arr)
    if arr.dtype == object:
        raise StoreError("object arrays cannot be stored")
    if half and np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float16)
    arr = np.ascontiguousarray(arr)
    dt = arr.dtype
    simple = dt.kind in "biufc" and dt.fields is None and dt.subdtype is None
    key = (dt.str, arr.shape)
    header = _NPY_HEADERS.get(key) if simple else None
    if header is not None:
        return header + arr.tobytes()
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    out = buf.getvalue()
    if simple:
        if len(_NPY_HEADERS) >= _NPY_HEADERS_MAX:
            _NPY_HEADERS.clear()
        _NPY_HEADERS[key] = out[:len(out) - arr.nbytes]
    return out


def decode_npy(data: bytes, what: str = "array") -> np.ndarray:
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any decode failure is one clear line
        raise StoreError(f"{what}: not a valid .npy ({e})") from None
