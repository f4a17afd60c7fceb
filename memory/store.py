"""The replay store of one agent: ``DIR/store.db`` (SQLite, WAL) + ``DIR/blobs/`` + ``DIR/bank/``.

One object, ``Store``, for the frames log, blobs and health; the tables with a life of their
own are objects on it with their own methods, as sqlite-utils' ``db["t"]``: ``store.jobs``
(queue and leases), ``store.candidates`` (buffers of unknown frames), ``store.bank`` (the module
registry) and ``store.reservoir`` (replay per known scene). Their logic lives in the small modules
beside it (frames, reservoir, candidates, jobs, registry, annotations).

Crash safety, in one paragraph: blobs are whole files at their hash name before any row names
them; every multi-row change is one ``BEGIN IMMEDIATE`` transaction; WAL with
``synchronous=NORMAL`` keeps every committed transaction across a process crash (kill -9), so a
call that returned is on disk and a call that did not return left nothing behind but, at worst,
an unreferenced blob file. Concurrency: WAL lets readers (the CLI) read while the agent writes;
writers wait on a busy timeout, and a busy error that outlives it becomes one ``StoreError`` line.

Typical use (the agent)::

    store = Store.open("runs/agent1")                      # creates DIR if needed
    fid = store.log_frame("drive-0", 17, 1.7, "day", {"day": .9, "night": .1}, novelty=0.2,
                          flagged=False, chosen_set="day", rgb=rgb, x=x,
                          features={"pooled": vec}, detections={"boxes": b, "scores": s,
                          "classes": c}, reservoir=("day", vec))   # offered in the row's transaction
    if store.bank.version() != seen_version: ...            # cheap poll for hot reload
"""
from __future__ import annotations

import json
import os
import sqlite3
import threading
import time as _time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Iterator
from urllib.parse import quote

import numpy as np
from sqlite_utils import Database

from memory import candidates as _cand
from memory import frames as _frames
from memory import jobs as _jobs
from memory import registry as _reg
from memory import prune as _prune
from memory import reservoir as _res
from memory.blobs import (PNG_FILTERS, BlobFiles, decode_npy, decode_png, encode_npy, encode_png,
                          normalize_ext, sha256_bytes)
from memory.candidates import Candidate, CandidateBuffers, CandidateItem
from memory.errors import StoreError
from memory.frames import Frame
from memory.jobs import Job, JobQueue
from memory.registry import BANK_DIR, BankEntry, BankRegistry
from memory.reservoir import ReservoirItem, ReservoirPolicy, Reservoirs
from memory.schema import SCHEMA_VERSION, migrate, read_version

DB_NAME = "store.db"
BLOB_DIR = "blobs"
SQLITE_MAGIC = b"SQLite format 3\x00"

__all__ = ["Store", "StoreConfig", "StoreError", "Frame", "Job", "BankEntry", "Candidate",
           "CandidateItem", "ReservoirItem", "SCHEMA_VERSION"]


class _Rollback(Exception):
    """Raised inside a write block to undo it (a dry run)."""


@dataclass
class StoreConfig:
    """Store policy, saved in the database when the store is created (an existing store keeps
    its saved config; change it with ``Store.update_config``)."""

    reservoir_capacity: int = 200  # items kept per known scene
    candidate_capacity: int = 400  # frames kept per new-scene candidate
    lease_s: float = 60.0  # job lease; a worker must heartbeat more often than this
    max_attempts: int = 3  # claims of one job before an expired lease marks it failed
    seed: int = 0  # reservoir draws
    png_compression: int = 1  # 0-9; 1 keeps logging cheap, PNG is lossless at any level
    png_rle: bool = True  # zlib RLE strategy: faster and smaller on camera frames
    png_filter: str = "up"  # one row filter: about half the encode time of "all", 4-23 % more bytes
    half_features: bool = True  # store floating feature tensors as float16
    fsync: bool = True  # fsync blob files before rename (power-loss safety)
    busy_timeout_s: float = 10.0  # how long a writer waits for another writer

    def __post_init__(self) -> None:
        if self.reservoir_capacity < 1 or self.candidate_capacity < 3:
            raise StoreError("store config: reservoir_capacity >= 1 and candidate_capacity >= 3")
        if self.lease_s <= 0 or self.max_attempts < 1:
            raise StoreError("store config: lease_s > 0 and max_attempts >= 1")
        if self.png_filter not in PNG_FILTERS:
            raise StoreError(f"store config: png_filter {self.png_filter!r} is not one of {', '.join(PNG_FILTERS)}")

    @classmethod
    def from_dict(cls, d: dict) -> "StoreConfig":
        """The store's saved config; unknown keys are refused (a store of another version)."""
        if not isinstance(d, dict):
            raise StoreError("store config: not an object")
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise StoreError(f"store config: unknown keys {unknown} (written by another version of rgbx?)")
        return cls(**{**_BEFORE_THEIR_KEYS, **d})


# what a store saved before a key existed meant by it: it keeps that, not the new default
_BEFORE_THEIR_KEYS = {"png_filter": "all"}


def _busy(e: Exception) -> bool:
    msg = str(e).lower()
    return isinstance(e, sqlite3.OperationalError) and ("locked" in msg or "busy" in msg)


def _check_sqlite_file(db_path: Path) -> None:
    """Refuse a file that is not SQLite before SQLite itself touches it."""
    with open(db_path, "rb") as f:
        head = f.read(16)
    if head != SQLITE_MAGIC:
        raise StoreError(f"{db_path}: not a SQLite database")


class Store:
    """One agent's replay store. Open with ``Store.open``; close (or use ``with``) when done.

    Thread-safe within a process (one lock around the connection); safe across processes
    (SQLite locking). All ids are ints; times are the caller's stream times (seconds, float)
    except ``created``/lease times, which are wall clock (``time.time()``).
    """

    def __init__(self, root: Path, conn: sqlite3.Connection, readonly: bool,
                 config: StoreConfig):
        self.root = root
        self.readonly = readonly
        self.conn = conn
        self.db = Database(conn)
        self.config = config
        self.blobs = BlobFiles(root / BLOB_DIR, fsync=config.fsync)
        self.policy = ReservoirPolicy(config.seed)
        # the tables with a life of their own, each an object with its methods (sqlite-utils' db["t"])
        self.jobs, self.candidates = JobQueue(self), CandidateBuffers(self)
        self.bank, self.reservoir = BankRegistry(self), Reservoirs(self)
        self._lock = threading.RLock()
        self._scratch = False  # a scratch_copy: its database is in memory, its blobs must not be written

    # ------------------------------------------------------------------ open / close

    @classmethod
    @contextmanager
    def scratch_copy(cls, path: str | Path) -> Iterator["Store"]:
        """A writable copy of the store's database in memory (migrated there, never on disk;
        blob writes refused): a command runs its write on it first, so bad arguments fail before
        the real store is opened for writing, migrated or given its folders."""
        src = cls.open(path, create=False, readonly=True, allow_older=True)
        mem = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
        try:
            try:
                src.conn.backup(mem)
            finally:
                src.close()
            mem.execute("PRAGMA foreign_keys = ON")  # refuse what the real store would refuse
            migrate(Database(mem))
            scratch = cls(src.root, mem, False, src.config)
            scratch._scratch = True
            yield scratch
        finally:
            mem.close()

    @classmethod
    def open(cls, path: str | Path, create: bool = True, config: StoreConfig | None = None,
             readonly: bool = False, allow_older: bool = False) -> "Store":
        """Open the store at directory ``path`` (created with ``config`` if absent and ``create``).

        ``readonly=True`` opens with SQLite ``mode=ro`` and never creates or migrates anything
        (the CLI's read commands). Raises StoreError, with nothing modified, for: a missing store
        when not creating, a file instead of a directory, a ``store.db`` that is not SQLite or not
        an rgbx store, or a schema newer than this code.
        """
        root = Path(path)
        if root.is_file():
            if root.name != DB_NAME:
                raise StoreError(f"{root}: not a store (a file; a store is a directory holding "
                                 f"{DB_NAME})")
            root = root.parent
        db_path = root / DB_NAME
        create = create and not readonly
        if root.exists() and not root.is_dir():
            raise StoreError(f"{root}: not a store directory")
        if not db_path.is_file():
            if not create:
                raise StoreError(f"{root}: not a store (no {DB_NAME})")
            if root.exists() and any(p.name != BLOB_DIR for p in root.iterdir()):
                raise StoreError(f"{root}: directory is not empty and holds no {DB_NAME}; "
                                 f"refusing to make a store there")
            root.mkdir(parents=True, exist_ok=True)
        elif db_path.stat().st_size > 0:
            _check_sqlite_file(db_path)
        cfg_in = config or StoreConfig()
        timeout = cfg_in.busy_timeout_s
        version = cls._peek_version(db_path, timeout) if db_path.is_file() else 0
        if version is None:
            raise StoreError(f"{db_path}: a SQLite database but not an rgbx store (no meta)")
        if version > SCHEMA_VERSION:
            raise StoreError(f"{db_path}: store schema version {version} is newer than this "
                             f"rgbx supports ({SCHEMA_VERSION}); upgrade rgbx")
        if version == 0 and db_path.is_file() and not create:
            raise StoreError(f"{db_path}: not a store (empty database)")
        if readonly:
            if version == 0:
                raise StoreError(f"{db_path}: not a store (empty database)")
            if version < SCHEMA_VERSION and not allow_older:  # allow_older: only for scratch_copy
                raise StoreError(f"{db_path}: store schema version {version} is older than "
                                 f"{SCHEMA_VERSION}; open it writable once to migrate")
            conn = cls._connect(db_path, timeout, readonly=True)
            saved = conn.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()
            cfg = StoreConfig.from_dict(json.loads(saved[0])) if saved else cfg_in
            return cls(root, conn, True, cfg)
        conn = cls._connect(db_path, timeout, readonly=False)
        deadline = _time.monotonic() + timeout
        while True:  # two processes creating one store at once: the loser waits and retries
            try:
                saved = cls._setup(conn, cfg_in)
                break
            except sqlite3.OperationalError as e:
                if _busy(e) and _time.monotonic() < deadline:
                    _time.sleep(0.02)
                    continue
                conn.close()
                raise StoreError(f"{db_path}: cannot open store ({e})") from None
            except sqlite3.DatabaseError as e:
                conn.close()
                raise StoreError(f"{db_path}: cannot open store ({e})") from None
        cfg = StoreConfig.from_dict(json.loads(saved[0]))
        (root / BLOB_DIR).mkdir(exist_ok=True)
        (root / BANK_DIR).mkdir(exist_ok=True)
        store = cls(root, conn, False, cfg)
        store.blobs.clean_tmp()
        return store

    @staticmethod
    def _setup(conn: sqlite3.Connection, cfg: StoreConfig) -> tuple[str]:
        """WAL, migrations and the saved config; returns the saved config row."""
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        migrate(Database(conn))
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('config', ?)",
                         [json.dumps(asdict(cfg))])
            conn.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('created', ?)",
                         [str(_time.time())])
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        return conn.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()

    @staticmethod
    def _connect(db_path: Path, timeout: float, readonly: bool) -> sqlite3.Connection:
        uri = f"file:{quote(str(db_path.resolve()))}" + ("?mode=ro" if readonly else "?mode=rw")
        if not readonly and not db_path.exists():
            uri = f"file:{quote(str(db_path.resolve()))}?mode=rwc"
        try:
            conn = sqlite3.connect(uri, uri=True, timeout=timeout, isolation_level=None,
                                   check_same_thread=False)
            conn.execute(f"PRAGMA busy_timeout = {int(timeout * 1000)}")
            conn.execute("PRAGMA foreign_keys = ON")
            if readonly and not os.access(db_path.parent, os.W_OK):
                try:
                    conn.execute("SELECT 1 FROM sqlite_master LIMIT 1").fetchall()
                except sqlite3.OperationalError as e:
                    if "unable to open" not in str(e) and "readonly" not in str(e):
                        raise
                    conn.close()
                    wal = db_path.with_name(db_path.name + "-wal")
                    if wal.is_file() and wal.stat().st_size > 0:  # immutable would skip its commits
                        raise StoreError(f"{db_path}: on read-only media but not cleanly closed (its -wal holds "
                                         "commits): copy the store to writable storage to read it") from None
                    # read-only media: a WAL database cannot make its -shm there; nothing can write
                    # it either, so it is opened as immutable (no locks, no -shm)
                    conn = sqlite3.connect(f"file:{quote(str(db_path.resolve()))}?mode=ro&immutable=1", uri=True,
                                           timeout=timeout, isolation_level=None, check_same_thread=False)
                    conn.execute("PRAGMA foreign_keys = ON")
        except sqlite3.DatabaseError as e:
            raise StoreError(f"{db_path}: cannot open ({e})") from None
        return conn

    @classmethod
    def _peek_version(cls, db_path: Path, timeout: float) -> int | None:
        """Schema version read over a read-only connection, before anything may write."""
        conn = cls._connect(db_path, timeout, readonly=True)
        try:
            return read_version(Database(conn))
        except sqlite3.DatabaseError as e:
            raise StoreError(f"{db_path}: not a usable SQLite database ({e})") from None
        finally:
            conn.close()

    def close(self) -> None:
        with self._lock:
            self.conn.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def background_logger(self, max_pending: int = 64):
        """A ``BackgroundLogger`` on this store: ``submit`` frames from the drive loop and let
        one writer thread pay for encoding and fsync (see memory.logger)."""
        from memory.logger import BackgroundLogger
        return BackgroundLogger(self, max_pending)

    def checkpointer(self, interval: float = 0.5):
        """A ``Checkpointer`` on this store: WAL checkpoints on a thread of their own every
        ``interval`` seconds, so no commit of the drive loop runs one (see memory.checkpointer)."""
        from memory.checkpointer import Checkpointer
        return Checkpointer(self, interval)

    # ------------------------------------------------------------------ transactions

    def _retry(self, fn, what: str):
        """Run ``fn`` retrying SQLite busy errors until the busy timeout; then one clear line."""
        deadline = _time.monotonic() + self.config.busy_timeout_s
        delay = 0.005
        while True:
            try:
                return fn()
            except sqlite3.OperationalError as e:
                if not _busy(e) or _time.monotonic() > deadline:
                    if _busy(e):
                        raise StoreError(f"{self.root}: store busy for more than "
                                         f"{self.config.busy_timeout_s:g} s ({what})") from None
                    raise
                _time.sleep(delay)
                delay = min(delay * 2, 0.2)

    @contextmanager
    def _write(self, what: str = "write") -> Iterator[sqlite3.Connection]:
        """One ``BEGIN IMMEDIATE`` transaction (re-entrant: an inner block joins the outer)."""
        if self.readonly:
            raise StoreError(f"{self.root}: store opened read-only ({what})")
        with self._lock:
            if self.conn.in_transaction:
                yield self.conn
                return
            self._retry(lambda: self.conn.execute("BEGIN IMMEDIATE"), what)
            try:
                yield self.conn
            except BaseException:
                if self.conn.in_transaction:
                    self.conn.execute("ROLLBACK")
                raise
            self._retry(lambda: self.conn.execute("COMMIT"), what)

    def _read(self, fn, what: str = "read"):
        with self._lock:
            return self._retry(lambda: fn(self.conn), what)

    def update_config(self, **changes: Any) -> StoreConfig:
        """Change saved policy (new reservoir scenes and candidates use the new capacities)."""
        cfg = StoreConfig.from_dict({**asdict(self.config), **changes})
        with self._write("update config") as c:
            c.execute("UPDATE meta SET value = ? WHERE key = 'config'", [json.dumps(asdict(cfg))])
        self.config = cfg
        self.blobs.fsync = cfg.fsync
        self.policy = ReservoirPolicy(cfg.seed)
        return cfg

    def meta_get(self, key: str, default: Any = None) -> Any:
        """A JSON value the agent keeps with its store (e.g. ``class_names``)."""
        r = self._read(lambda c: c.execute("SELECT value FROM meta WHERE key = ?",
                                           [f"user:{key}"]).fetchone())
        return default if r is None else json.loads(r[0])

    def meta_set(self, key: str, value: Any) -> None:
        with self._write("meta") as c:
            c.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)",
                      [f"user:{key}", json.dumps(value)])

    # ------------------------------------------------------------------ blobs

    def _blob_row(self, c: sqlite3.Connection, sha: str, ext: str, size: int, data: bytes) -> None:
        """The blob's row, inside the caller's write transaction. A prune in another process may
        have unlinked the file after this write found it in place (a duplicate) and before this
        transaction took the lock; prune unlinks only under that lock, so the file is checked
        here and written again when gone (see ``_unlink_unnamed``)."""
        c.execute("INSERT OR IGNORE INTO blobs(sha, ext, bytes, created) VALUES (?, ?, ?, ?)",
                  [sha, ext, size, _time.time()])
        try:
            whole = os.stat(self.blobs.path(sha, ext)).st_size == size
        except FileNotFoundError:
            whole = False
        if not whole:
            self.blobs.put_many([(data, ext)])
            self.blobs.sync_dirs([sha])

    def _write_blobs(self, items: list[tuple[bytes, str]], what: str = "put blob"
                     ) -> list[tuple[str, str, int, bytes]]:
        """Blob files of ``(bytes, ext)`` items, written together, then each one's folder synced
        once (a duplicate's too: its writer may have crashed before syncing it): rows
        ``(sha, ext, size, bytes)`` for ``_blob_row``."""
        if items and (self.readonly or self._scratch):
            raise StoreError(f"{self.root}: store opened read-only ({what})")
        exts = [normalize_ext(ext) for _, ext in items]
        put = self.blobs.put_many(items)
        self.blobs.sync_dirs([sha for sha, _ in put])
        return [(sha, ext, len(data), data) for (sha, _), ext, (data, _) in zip(put, exts, items)]

    def put_blob(self, data: bytes, ext: str = ".bin") -> str:
        """Store bytes by content; returns the sha256 (a duplicate is stored once)."""
        (sha, ext, n, data), = self._write_blobs([(bytes(data), ext)])
        with self._write("put blob") as c:
            self._blob_row(c, sha, ext, n, data)
        return sha

    def put_array(self, arr: np.ndarray, half: bool | None = None) -> str:
        """Store an array as ``.npy`` (floating -> float16 when ``half``, default from config)."""
        return self.put_blob(encode_npy(arr, self.config.half_features if half is None else half),
                             ".npy")

    def put_image(self, img: np.ndarray) -> str:
        """Store an HxW or HxWx3 (RGB order) uint8 image as lossless PNG."""
        return self.put_blob(self._png(img), ".png")

    def _png(self, img: np.ndarray) -> bytes:
        return encode_png(img, self.config.png_compression, self.config.png_rle, self.config.png_filter)

    def blob_ext(self, sha: str) -> str:
        r = self._read(lambda c: c.execute("SELECT ext FROM blobs WHERE sha = ?",
                                           [sha]).fetchone())
        if r is None:
            raise StoreError(f"blob {str(sha)[:12]}: not in this store")
        return r[0]

    def blob_path(self, sha: str) -> Path:
        return self.blobs.path(sha, self.blob_ext(sha))

    def get_blob(self, sha: str) -> bytes:
        """The blob's bytes after checking their hash (StoreError if missing or corrupt)."""
        return self.blobs.get(sha, self.blob_ext(sha))

    def get_array(self, sha: str) -> np.ndarray:
        return decode_npy(self.get_blob(sha), f"blob {sha[:12]}")

    def get_image(self, sha: str) -> np.ndarray:
        """HxW or HxWx3 uint8 (RGB order)."""
        return decode_png(self.get_blob(sha), f"blob {sha[:12]}")

    # ------------------------------------------------------------------ frames

    def log_frame(self, drive: str | None, index: int | None, time: float | None,
                  predicted_scene: str | None, probs: dict | list | None, novelty: float | None,
                  flagged: bool, chosen_set: str | None, rgb: np.ndarray | None = None,
                  x: np.ndarray | None = None, features: dict[str, np.ndarray] | None = None,
                  detections: dict | None = None, labels: dict | None = None,
                  true_scene: str | None = None,
                  reservoir: tuple[str, np.ndarray] | None = None) -> int:
        """Log one frame; returns its id only after the row is committed (blobs written first).

        ``rgb`` HxWx3 RGB uint8 and ``x`` HxW uint8 (same HxW) are stored as PNG blobs;
        ``features`` as ``.npy`` blobs (float16 by config). ``detections`` / ``labels``: dicts
        of arrays or lists (e.g. ``{"boxes": (N,4) xyxy, "scores": (N,), "classes": (N,)}`` and
        ``{"boxes": ..., "labels": ...}``), stored as compact JSON (floats rounded to 1e-3).
        ``reservoir``: ``(scene, pooled features)`` offered to that scene's reservoir in the same
        transaction as the row (``store.reservoir.offer`` would commit a second one per frame).
        """
        if reservoir is not None:
            _res.check_scene(reservoir[0])  # before any blob is written
        blobs, shas, hw, feats = self._frame_blobs(f"frame {drive}/{index}", rgb, x, features)
        values = {"drive": drive, "frame_index": None if index is None else int(index),
                  "time": None if time is None else float(time),
                  "predicted_scene": predicted_scene, "probs": _frames.dumps(probs),
                  "novelty": None if novelty is None else float(novelty),
                  "flagged": int(bool(flagged)), "chosen_set": chosen_set,
                  "rgb": shas["rgb"], "x": shas["x"],
                  "width": None if hw is None else int(hw[1]),
                  "height": None if hw is None else int(hw[0]),
                  "detections": _frames.dumps(detections), "labels": _frames.dumps(labels),
                  "true_scene": true_scene, "created": _time.time()}
        with self._write("log frame") as c:
            for b in blobs:
                self._blob_row(c, *b)
            fid = _frames.insert(c, values)
            self._feature_rows(c, fid, feats)
            if reservoir is not None:
                _res.offer(c, self.policy, reservoir[0], fid, np.asarray(reservoir[1]), self.config.reservoir_capacity)
        return fid

    def keep_images(self, frame_id: int, rgb: np.ndarray, x: np.ndarray,
                    features: dict[str, np.ndarray] | None = None) -> None:
        """Give a frame logged without images its images and tensors, as ``log_frame`` would
        have stored them (the agent keeps a frame's images only once its stretch turns unknown;
        blobs are written first, the row changes in one transaction)."""
        def check(c):
            if rgb is None or x is None:
                raise StoreError(f"frame {frame_id}: keep_images needs both images")
            f = _frames.get_many(c, [frame_id])[0]
            if f.rgb is not None or f.x is not None:
                raise StoreError(f"frame {frame_id}: already has its images")
            if set(f.features) & set(features or {}):
                raise StoreError(f"frame {frame_id}: already has features {sorted(set(f.features) & set(features))}")

        self._read(check, "keep images")  # before any blob is written
        blobs, shas, hw, feats = self._frame_blobs(f"frame {frame_id}", rgb, x, features, "keep images")
        with self._write("keep images") as c:
            check(c)  # again, inside the transaction: another writer may have been first
            for b in blobs:
                self._blob_row(c, *b)
            c.execute("UPDATE frames SET rgb = ?, x = ?, width = ?, height = ? WHERE id = ?",
                      [shas["rgb"], shas["x"], int(hw[1]), int(hw[0]), int(frame_id)])
            self._feature_rows(c, int(frame_id), feats)

    def _frame_blobs(self, what: str, rgb, x, features, call: str = "log frame", half: bool | None = None):
        """A frame's images (PNG) and tensors (``.npy``, float16 when ``half``, default the
        config's) written as blobs, their folders synced: (blob rows, {"rgb", "x"} shas, (H, W)
        or None, feature rows)."""
        half = self.config.half_features if half is None else half
        if rgb is not None and x is not None and np.asarray(rgb).shape[:2] != np.asarray(x).shape[:2]:
            raise StoreError(f"{what}: rgb {np.shape(rgb)} and x {np.shape(x)} do not pair")
        images = [(key, img) for key, img in (("rgb", rgb), ("x", x)) if img is not None]
        hw = np.asarray(images[-1][1]).shape[:2] if images else None
        tensors = [self._npy(name, arr, half) for name, arr in (features or {}).items()]
        blobs = self._write_blobs([(self._png(img), ".png") for _, img in images]
                                  + [(t[0], ".npy") for t in tensors], call)
        shas: dict[str, str | None] = {"rgb": None, "x": None}
        shas.update({key: b[0] for (key, _), b in zip(images, blobs)})
        feats = [(b, *t[1:]) for b, t in zip(blobs[len(images):], tensors)]
        return blobs, shas, hw, feats

    @staticmethod
    def _feature_rows(c: sqlite3.Connection, frame_id: int, feats) -> None:
        for b, name, shape, dtype in feats:
            c.execute("INSERT INTO features(frame_id, name, sha, shape, dtype) "
                      "VALUES (?, ?, ?, ?, ?)", [frame_id, name, b[0], shape, dtype])

    @staticmethod
    def _npy(name: str, arr: np.ndarray, half: bool) -> tuple[bytes, str, str, str]:
        """One feature tensor as a blob's bytes: (``.npy`` bytes, name, shape json, dtype)."""
        arr = np.asarray(arr)
        halved = half and np.issubdtype(arr.dtype, np.floating)
        return encode_npy(arr, half), str(name), json.dumps(list(arr.shape)), "float16" if halved else arr.dtype.name

    def put_features(self, frame_id: int, features: dict[str, np.ndarray],
                     half: bool | None = None) -> None:
        """Add or replace cached tensors of a frame (e.g. frozen BiFPN outputs for a job)."""
        _, _, _, rows = self._frame_blobs(f"frame {frame_id}", None, None, features, "put features", half)
        with self._write("put features") as c:
            _frames.get_many(c, [frame_id])
            for b, name, shape, dtype in rows:
                self._blob_row(c, *b)
                c.execute("INSERT OR REPLACE INTO features(frame_id, name, sha, shape, dtype) "
                          "VALUES (?, ?, ?, ?, ?)", [int(frame_id), name, b[0], shape, dtype])

    def get_features(self, frame_id: int, names: list[str] | None = None
                     ) -> dict[str, np.ndarray]:
        """A frame's cached tensors by name (all, or ``names``; a missing name is an error)."""
        fmap = self.frame(frame_id).features
        want = list(fmap) if names is None else list(names)
        missing = [n for n in want if n not in fmap]
        if missing:
            raise StoreError(f"frame {frame_id}: no cached feature {missing[0]!r}")
        return {n: self.get_array(fmap[n]) for n in want}

    def feature_batch(self, frame_ids: list[int], name: str) -> np.ndarray:
        """One cached tensor per frame, stacked in ``frame_ids`` order: (N, *shape).
        StoreError names the first frame that lacks it (or whose shape differs)."""
        ids = [int(i) for i in frame_ids]
        fmap = self._read(lambda c: _frames.feature_map(c, ids))
        arrays = []
        for fid in ids:
            if name not in fmap[fid]:
                raise StoreError(f"frame {fid}: no cached feature {name!r}")
            arrays.append(self.get_array(fmap[fid][name]))
            if arrays[-1].shape != arrays[0].shape:
                raise StoreError(f"frame {fid}: feature {name!r} has shape {arrays[-1].shape}, "
                                 f"not {arrays[0].shape} like frame {ids[0]}")
        if not arrays:
            raise StoreError(f"feature {name!r}: no frames given")
        return np.stack(arrays)

    def frame(self, frame_id: int) -> Frame:
        return self._read(lambda c: _frames.get_many(c, [frame_id]))[0]

    def frames(self, ids: list[int] | None = None, drive: str | None = None,
               flagged: bool | None = None, since_id: int = 0,
               limit: int | None = None) -> list[Frame]:
        """Frames by id list (in that order), or filtered by drive / flagged, oldest first."""
        if ids is not None:
            return self._read(lambda c: _frames.get_many(c, list(ids)))
        return self._read(lambda c: _frames.query(c, drive, flagged, since_id, limit))

    def frame_count(self) -> int:
        return self._read(lambda c: c.execute("SELECT COUNT(*) FROM frames").fetchone()[0])

    # ------------------------------------------------------------------ health and stats

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` ("ok" when healthy)."""
        return self._read(lambda c: "; ".join(r[0] for r in c.execute("PRAGMA integrity_check")))

    def verify_blobs(self, rehash: bool = True) -> list[str]:
        """Problems with blobs named by any row: missing row, missing file, wrong hash/size."""
        def refs(c):
            return c.execute(
                "SELECT rgb FROM frames WHERE rgb IS NOT NULL UNION "
                "SELECT x FROM frames WHERE x IS NOT NULL UNION SELECT sha FROM features").fetchall()
        problems = []
        rows = {r[0]: (r[1], r[2]) for r in self._read(
            lambda c: c.execute("SELECT sha, ext, bytes FROM blobs").fetchall())}
        for (sha,) in self._read(refs):
            if sha not in rows:
                problems.append(f"blob {sha[:12]}: referenced but not registered")
                continue
            ext, size = rows[sha]
            p = self.blobs.path(sha, ext)
            if not p.is_file():
                problems.append(f"blob {sha[:12]}: file missing: {p}")
            elif p.stat().st_size != size:
                problems.append(f"blob {sha[:12]}: size {p.stat().st_size} != {size}: {p}")
            elif rehash and sha256_bytes(p.read_bytes()) != sha:
                problems.append(f"blob {sha[:12]}: sha256 mismatch: {p}")
        return problems

    def prune(self, keep_last: int | None = None, older_than_s: float | None = None,
              dry_run: bool = False, min_file_age_s: float = _prune.STALE_TMP_S) -> dict:
        """Drop old frames nobody needs (see ``memory.prune``), the blobs only they named, and
        blob files no row names; returns the counts (what it would do, with ``dry_run``)."""
        _prune.check_policy(keep_last, older_than_s)
        now = _time.time()
        try:
            with self._write("prune") as c:
                ids = _prune.victims(c, keep_last, older_than_s, now)
                gone = _prune.drop_frames(c, ids)
                if dry_run:
                    raise _Rollback
        except _Rollback:
            pass
        # the dropped blobs' files are counted once, as dropped blobs, not again as unnamed files
        registered = {r[0] for r in self._read(lambda c: c.execute("SELECT sha FROM blobs").fetchall())}
        registered |= {sha for sha, _ in gone}
        orphans = _prune.unnamed_files(self.blobs.root, registered, now, min_file_age_s)
        # after commit: a crash leaves unnamed files only
        freed = self._unlink_unnamed([self.blobs.path(sha, ext) for sha, ext in gone] + orphans, dry_run)
        if not dry_run:
            self.blobs.clean_tmp()
        return {"frames_dropped": len(ids), "blobs_dropped": len(gone), "unnamed_files": len(orphans),
                "bytes_freed": freed, "dry_run": dry_run}

    def _unlink_unnamed(self, paths: list[Path], dry_run: bool = False) -> int:
        """Unlink blob files that no blob row names, under the write lock and checking each row
        again: a writer that found a file in place as its duplicate names it in a row of its own
        transaction, and checks the file there (``_blob_row``). Returns the bytes freed (with
        ``dry_run``, the bytes it would free: the dry run's dropped rows were rolled back)."""
        if dry_run:
            return sum(p.stat().st_size for p in paths if p.is_file())
        freed = 0
        with self._write("prune files") as c:
            for p in paths:
                sha = p.name.split(".", 1)[0]
                if c.execute("SELECT 1 FROM blobs WHERE sha = ?", [sha]).fetchone() is not None:
                    continue  # named again since the prune's first transaction
                try:
                    freed += p.stat().st_size
                    p.unlink()
                except FileNotFoundError:
                    pass
        return freed

    def stats(self) -> dict:
        """Counts for ``rgbx memory stats``: frames, flagged, reservoir fill, candidates, jobs,
        bank, blob count and bytes, database bytes, schema and bank versions."""
        def q(c):
            one = lambda sql: c.execute(sql).fetchone()  # noqa: E731
            frames, flagged = one("SELECT COUNT(*), COALESCE(SUM(flagged), 0) FROM frames")
            nblobs, nbytes = one("SELECT COUNT(*), COALESCE(SUM(bytes), 0) FROM blobs")
            cands = [dict(id=k.id, status=k.status, count=k.count, seen=k.seen,
                          capacity=k.capacity, t_first=k.t_first, t_last=k.t_last)
                     for k in _cand.all_(c)]
            labelled = one("SELECT COUNT(*) FROM frames WHERE labels IS NOT NULL")[0]
            annotated = one("SELECT COUNT(*) FROM frames WHERE annotations IS NOT NULL")[0]
            return dict(frames=frames, flagged=flagged, labelled=labelled, annotated=annotated,
                        reservoir=_res.counts(c), candidates=cands, jobs=_jobs.counts(c),
                        bank=_reg.counts(c), bank_version=_reg.bank_version(c),
                        blobs=nblobs, blob_bytes=nbytes,
                        blob_bytes_per_frame=(nbytes / frames) if frames else 0.0)
        out = self._read(q)
        db_bytes = sum(p.stat().st_size for p in self.root.glob(DB_NAME + "*") if p.is_file())
        out.update(db_bytes=db_bytes, schema_version=SCHEMA_VERSION, root=str(self.root))
        return out
