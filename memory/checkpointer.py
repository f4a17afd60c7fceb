"""WAL checkpoints on a thread of their own, so that a frame's commit never runs one.

Why: SQLite checkpoints automatically inside the commit that takes the write-ahead log past 1,000
pages. That commit copies the pages into the database file and fsyncs it: one frame in a hundred or so
of the agent's loop waits as long as many frames (docs/results/onnx.md). A ``Checkpointer``
runs a PASSIVE checkpoint from its own connection every ``interval`` seconds instead. PASSIVE
never waits for the writer and never blocks it; the next commit after a complete checkpoint
restarts the log from its start, reusing the file. The writer keeps an automatic checkpoint at
``backstop_pages`` in case this thread falls behind or stops. A checkpoint copies only committed
pages, so what a crash can lose does not change.
"""
from __future__ import annotations

import contextlib
import sqlite3
import threading
from pathlib import Path

from memory.errors import StoreError
from memory.store import DB_NAME

DEFAULT_AUTOCHECKPOINT = 1000  # SQLite's own, put back on close


class Checkpointer:
    """Checkpoints ``store``'s database every ``interval`` seconds until ``close()``.

    Use as a context manager, or call ``close()`` before the store closes. ``runs`` counts the
    checkpoints made; ``error`` holds the one that stopped the thread (the backstop then serves).
    """

    def __init__(self, store, interval: float = 0.5, backstop_pages: int = 10_000):
        if interval <= 0 or backstop_pages < 1:
            raise ValueError(f"checkpointer: interval {interval} s and backstop {backstop_pages} pages must be > 0")
        self._store, self.interval, self.backstop_pages = store, float(interval), int(backstop_pages)
        self.runs, self.error = 0, None
        if store.readonly:
            raise StoreError(f"{store.root}: store opened read-only (checkpointer)")
        self._conn = sqlite3.connect(Path(store.root) / DB_NAME, timeout=store.config.busy_timeout_s,
                                     isolation_level=None, check_same_thread=False)
        with store._lock:
            store.conn.execute(f"PRAGMA wal_autocheckpoint = {self.backstop_pages}")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rgbx-store-checkpoint", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.interval):
                self._conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()
                self.runs += 1
        except sqlite3.Error as e:  # the writer's backstop checkpoints from now on
            self.error = e

    def close(self) -> None:
        """Stop the thread, close its connection and give the writer SQLite's own checkpoints back."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join()
        self._conn.close()
        with self._store._lock, contextlib.suppress(sqlite3.ProgrammingError):  # the store closed first
            self._store.conn.execute(f"PRAGMA wal_autocheckpoint = {DEFAULT_AUTOCHECKPOINT}")

    def __enter__(self) -> "Checkpointer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
