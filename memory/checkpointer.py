"""WAL checkpoints on a thread of their own, so that a frame's commit never runs one.

Why: SQLite checkpoints automatically inside the commit that takes the write-ahead log past 1,000
pages: that one commit copies the pages into the database file and fsyncs it, while the drive
loop waits (docs/design.md). A ``Checkpointer`` runs a PASSIVE checkpoint from its own connection
every ``interval`` seconds instead. PASSIVE never waits for the writer and never blocks it; the
next commit after a complete checkpoint restarts the log from its start, reusing the file. The
writer keeps an automatic checkpoint at ``backstop_pages`` while the thread runs, and gets its
own setting back when the thread stops or fails. A checkpoint copies only committed pages, so
what a crash can lose does not change.
"""
from __future__ import annotations

import contextlib
import sqlite3
import threading

from memory.errors import StoreError
from memory.store import DB_NAME, Store


class Checkpointer:
    """Checkpoints ``store``'s database every ``interval`` seconds until ``close()``.

    Use as a context manager, or call ``close()`` before the store closes. ``runs`` counts the
    checkpoints that completed; ``error`` holds the one that stopped the thread (the writer's own
    automatic checkpoint is back from then on).
    """

    def __init__(self, store: Store, interval: float = 0.5, backstop_pages: int = 10_000):
        if interval <= 0 or backstop_pages < 1:
            raise ValueError(f"checkpointer: interval {interval} s and backstop {backstop_pages} pages must be > 0")
        if store.readonly or store._scratch:
            raise StoreError(f"{store.root}: store opened read-only or a scratch copy (checkpointer)")
        self._store, self.interval, self.backstop_pages = store, float(interval), int(backstop_pages)
        self.runs, self.error = 0, None
        with store._lock:
            self._writer_pages = int(store.conn.execute("PRAGMA wal_autocheckpoint").fetchone()[0])
        # the store's own connection settings: resolved path, busy timeout, threads allowed
        self._conn = Store._connect(store.root / DB_NAME, store.config.busy_timeout_s, readonly=False)
        try:
            self._set_writer(self.backstop_pages)
        except BaseException:
            self._conn.close()
            raise
        self._stop, self._done = threading.Event(), False
        self._thread = threading.Thread(target=self._run, name="rgbx-store-checkpoint", daemon=True)
        self._thread.start()

    def _set_writer(self, pages: int) -> None:
        with self._store._lock, contextlib.suppress(sqlite3.ProgrammingError):  # the store closed first
            self._store.conn.execute(f"PRAGMA wal_autocheckpoint = {int(pages)}")

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.interval):
                busy = self._conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()[0]
                self.runs += not busy
        except sqlite3.Error as e:
            self.error = e
            self._set_writer(self._writer_pages)

    def close(self) -> None:
        """Stop the thread, close its connection and give the writer its own checkpoints back."""
        if self._done:
            return
        self._done = True
        self._stop.set()
        self._thread.join()
        try:
            self._conn.close()
        finally:
            self._set_writer(self._writer_pages)

    def __enter__(self) -> "Checkpointer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
