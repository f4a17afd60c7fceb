"""Candidate buffer for unknown scenes: flagged frames grouped into new-scene candidates.

A candidate has a capacity. When it is full, the rule that decides which frame goes keeps the
candidate's time spread: among the frames strictly between the first and the last, drop the one
whose neighbours are closest in time (the densest spot). Repeated, this thins the buffer towards
even spacing over the whole span, so a long unknown segment stays represented from start to end
(adaptation splits train / held-out by time and needs both ends), and the first and last frames
(the span) are never lost.
"""
from __future__ import annotations

import json
import sqlite3
import time as _time
from dataclasses import dataclass, field

import numpy as np

from memory.blobs import decode_npy, encode_npy
from memory.errors import StoreError

STATUSES = ("open", "closed", "queued", "adapted", "discarded")


@dataclass
class Candidate:
    id: int
    status: str
    opened: float
    t_first: float | None
    t_last: float | None
    count: int  # frames kept now
    seen: int  # frames ever added
    capacity: int
    closed: float | None
    info: dict = field(default_factory=dict)

    @property
    def span(self) -> float:
        return 0.0 if self.t_first is None else float(self.t_last - self.t_first)


@dataclass
class CandidateItem:
    frame_id: int
    time: float
    features: np.ndarray | None


_COLS = "id, status, opened, t_first, t_last, count, seen, capacity, closed, info"


def _row(r) -> Candidate:
    return Candidate(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8],
                     json.loads(r[9]) if r[9] else {})


def open_(conn: sqlite3.Connection, time: float, capacity: int, info: dict | None) -> int:
    cur = conn.execute("INSERT INTO candidates(status, opened, count, seen, capacity, info) "
                       "VALUES ('open', ?, 0, 0, ?, ?)",
                       [float(time), int(capacity), json.dumps(info or {})])
    return int(cur.lastrowid)


def get(conn: sqlite3.Connection, cand_id: int) -> Candidate:
    r = conn.execute(f"SELECT {_COLS} FROM candidates WHERE id = ?", [int(cand_id)]).fetchone()
    if r is None:
        raise StoreError(f"candidate {cand_id}: no such candidate")
    return _row(r)


def choose_evict(times: np.ndarray) -> int:
    """Index (into time-sorted ``times``) of the frame to drop: the interior one in the densest spot."""
    if len(times) < 3:
        return len(times) - 1
    gaps = times[2:] - times[:-2]  # distance between the neighbours of each interior frame
    return int(np.argmin(gaps)) + 1


def add(conn: sqlite3.Connection, cand_id: int, frame_id: int, time: float,
        features: np.ndarray | None) -> bool:
    """Add a frame inside the caller's transaction; returns False if it was already there."""
    c = get(conn, cand_id)
    if c.status != "open":
        raise StoreError(f"candidate {cand_id} is {c.status}, not open")
    cur = conn.execute(
        "INSERT OR IGNORE INTO candidate_items(candidate_id, frame_id, time, features) "
        "VALUES (?, ?, ?, ?)",
        [c.id, int(frame_id), float(time),
         None if features is None else encode_npy(features)])
    if cur.rowcount == 0:
        return False
    count = c.count + 1
    if count > c.capacity:
        rows = conn.execute("SELECT frame_id, time FROM candidate_items WHERE candidate_id = ? "
                            "ORDER BY time, frame_id", [c.id]).fetchall()
        k = choose_evict(np.array([r[1] for r in rows], dtype=np.float64))
        conn.execute("DELETE FROM candidate_items WHERE candidate_id = ? AND frame_id = ?",
                     [c.id, rows[k][0]])
        count -= 1
    t_first = float(time) if c.t_first is None else min(c.t_first, float(time))
    t_last = float(time) if c.t_last is None else max(c.t_last, float(time))
    conn.execute("UPDATE candidates SET count = ?, seen = seen + 1, t_first = ?, t_last = ? "
                 "WHERE id = ?", [count, t_first, t_last, c.id])
    return True


def set_status(conn: sqlite3.Connection, cand_id: int, status: str,
               info: dict | None = None) -> None:
    if status not in STATUSES:
        raise StoreError(f"candidate status {status!r}: expected one of {', '.join(STATUSES)}")
    get(conn, cand_id)
    closed = _time.time() if status != "open" else None
    if info is None:
        conn.execute("UPDATE candidates SET status = ?, closed = COALESCE(closed, ?) "
                     "WHERE id = ?", [status, closed, int(cand_id)])
    else:
        conn.execute("UPDATE candidates SET status = ?, closed = COALESCE(closed, ?), info = ? "
                     "WHERE id = ?", [status, closed, json.dumps(info), int(cand_id)])


def reopen(conn: sqlite3.Connection, cand_id: int, info: dict) -> Candidate:
    """Buffer into a candidate again (its scene is back as unknown frames); ``info`` is merged
    into its own, with ``seen_at_reopen`` (what it had seen before). Only an adapted candidate
    reopens: a queued one is a job's input, a discarded one backs no scene."""
    c = get(conn, cand_id)
    if c.status != "adapted":
        raise StoreError(f"candidate {cand_id} is {c.status}: only an adapted one reopens")
    conn.execute("UPDATE candidates SET status = 'open', closed = NULL, info = ? WHERE id = ?",
                 [json.dumps({**c.info, **info, "seen_at_reopen": c.seen}), c.id])
    return get(conn, cand_id)


def all_(conn: sqlite3.Connection, status: str | None = None) -> list[Candidate]:
    if status is None:
        rows = conn.execute(f"SELECT {_COLS} FROM candidates ORDER BY id").fetchall()
    else:
        rows = conn.execute(f"SELECT {_COLS} FROM candidates WHERE status = ? ORDER BY id",
                            [status]).fetchall()
    return [_row(r) for r in rows]


def items(conn: sqlite3.Connection, cand_id: int, with_features: bool = True
          ) -> list[CandidateItem]:
    get(conn, cand_id)
    rows = conn.execute("SELECT frame_id, time, features FROM candidate_items "
                        "WHERE candidate_id = ? ORDER BY time, frame_id", [int(cand_id)]).fetchall()
    return [CandidateItem(r[0], r[1], decode_npy(r[2], f"candidate {cand_id} frame {r[0]}")
                          if (with_features and r[2] is not None) else None) for r in rows]


class CandidateBuffers:
    """``store.candidates``: the buffers of frames of no known scene, and their labelling round trip."""

    def __init__(self, store):
        self._store = store

    def open(self, time: float, capacity: int | None = None, info: dict | None = None) -> int:
        """Open a new-scene candidate at stream time ``time``; returns its id."""
        with self._store._write("open candidate") as c:
            return open_(c, time, capacity or self._store.config.candidate_capacity, info)

    def add(self, cand_id: int, frame_id: int, time: float, features: np.ndarray | None = None) -> bool:
        """Buffer a flagged frame; at capacity, the frame in the densest time spot is dropped.
        False if the frame was already in the candidate."""
        with self._store._write("candidate add") as c:
            return add(c, cand_id, frame_id, time, features)

    def close(self, cand_id: int, status: str = "closed", info: dict | None = None) -> None:
        """Stop buffering (status: closed, queued, adapted or discarded; ``info`` replaces it)."""
        with self._store._write("close candidate") as c:
            set_status(c, cand_id, status, info)

    def reopen(self, cand_id: int, info: dict | None = None) -> Candidate:
        """Buffer into an adapted candidate again; ``info`` is merged into its own."""
        with self._store._write("reopen candidate") as c:
            return reopen(c, cand_id, info or {})

    def get(self, cand_id: int) -> Candidate:
        return self._store._read(lambda c: get(c, cand_id))

    def list(self, status: str | None = None) -> list[Candidate]:
        return self._store._read(lambda c: all_(c, status))

    def frames(self, cand_id: int, with_features: bool = True) -> list[CandidateItem]:
        """The candidate's kept frames in time order (frame_id, time, features)."""
        return self._store._read(lambda c: items(c, cand_id, with_features))

    def export(self, cand_id: int, out, class_names: list[str] | None = None):
        """Write the candidate's frames as a paired-COCO folder for labelling (see annotations)."""
        from memory.annotations import export_candidate
        return export_candidate(self._store, cand_id, out, class_names)

    def import_labels(self, cand_id: int, coco_json) -> int:
        """Attach a labelled COCO json (from ``export``) to the frames; images updated."""
        from memory.annotations import import_labels
        return import_labels(self._store, cand_id, coco_json)
