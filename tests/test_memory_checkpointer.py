"""The store's background checkpointer: the drive loop's commits never run a WAL checkpoint,
the log is still restarted from its start, and closing (or a failing thread) gives the writer its
own automatic checkpoint back."""
from __future__ import annotations

import sqlite3
import time

import numpy as np
import pytest

from memory import Store, StoreError


def _frame(s: Store, i: int) -> int:
    return s.log_frame("d0", i, i / 10, "day", {"day": 0.9}, 1.0, False, "day",
                       detections={"boxes": np.zeros((3, 4), np.float32)},
                       reservoir=("day", np.full(64, i, np.float32)))


def _wal_frames(s: Store) -> int:
    return s.conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()[1]


def _wait(cond, seconds: float = 10.0) -> bool:
    end = time.monotonic() + seconds
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


def test_the_thread_checkpoints_and_the_writer_only_keeps_a_backstop(tmp_path):
    with Store.open(tmp_path / "agent") as s:
        with s.checkpointer(interval=0.01) as ck:
            assert s.conn.execute("PRAGMA wal_autocheckpoint").fetchone()[0] == ck.backstop_pages
            for i in range(150):  # about 3 pages a frame; the control below keeps all of them in the log
                _frame(s, i)
            runs = ck.runs
            assert _wait(lambda: ck.runs >= runs + 2)  # two checkpoints after the last commit
            _frame(s, 150)  # the first commit after a complete checkpoint restarts the log
            assert _wal_frames(s) < 20
            assert ck.error is None
        assert not ck._thread.is_alive()
        assert s.conn.execute("PRAGMA wal_autocheckpoint").fetchone()[0] == 1000  # SQLite's, as before
        ck.close()  # twice is harmless
        assert s.frame_count() == 151


def test_without_it_the_backstop_lets_the_log_grow(tmp_path):
    """The control: the same frames under the backstop alone leave them all in the log, so the
    test above sees the thread's work."""
    with Store.open(tmp_path / "agent") as s:
        s.conn.execute("PRAGMA wal_autocheckpoint = 10000")
        for i in range(151):
            _frame(s, i)
        assert _wal_frames(s) > 150


class _Failing:
    def execute(self, sql):
        raise sqlite3.OperationalError("disk I/O error (injected)")

    def close(self):
        pass


def test_a_failing_checkpoint_stops_the_thread_and_gives_the_writer_its_own_back(tmp_path, monkeypatch):
    with Store.open(tmp_path / "agent") as s:
        s.conn.execute("PRAGMA wal_autocheckpoint = 700")
        monkeypatch.setattr(Store, "_connect", staticmethod(lambda *a, **kw: _Failing()))  # the thread's connection
        ck = s.checkpointer(interval=0.01)
        ck._thread.join(10)
        assert not ck._thread.is_alive() and isinstance(ck.error, sqlite3.OperationalError)
        assert ck.runs == 0
        assert s.conn.execute("PRAGMA wal_autocheckpoint").fetchone()[0] == 700
        _frame(s, 0)  # the store writes on
        ck.close()
        assert s.conn.execute("PRAGMA wal_autocheckpoint").fetchone()[0] == 700


def test_refusals(tmp_path):
    with Store.open(tmp_path / "agent") as s:
        _frame(s, 0)
        with pytest.raises(ValueError, match="interval"):
            s.checkpointer(interval=0)
    with Store.open(tmp_path / "agent", create=False, readonly=True) as ro:
        with pytest.raises(StoreError, match="read-only"):
            ro.checkpointer()
    with Store.scratch_copy(tmp_path / "agent") as scratch:
        with pytest.raises(StoreError, match="scratch"):  # it would checkpoint the real file
            scratch.checkpointer()
