"""Adaptation job queue: ``pending -> running -> done | failed | rejected``.

Why leases: a worker that dies (kill -9, OOM, power) cannot say so. A claimed job carries its owner
and a lease deadline the owner must keep pushing forward (heartbeat); once the deadline passes the
job goes back to ``pending`` (or to ``failed`` after ``max_attempts`` claims). Claiming is one
``UPDATE ... WHERE status = 'pending' ... RETURNING`` inside ``BEGIN IMMEDIATE``, so two workers
can never both get the same job, and every later write of a job (heartbeat, finish) is checked
against the owner, so a worker whose lease was taken over cannot finish the job a second time.
"""
from __future__ import annotations

import json
import sqlite3
import time as _time
from dataclasses import dataclass, field

from memory.errors import StoreError

STATUSES = ("pending", "running", "done", "failed", "rejected")
FINAL = ("done", "failed", "rejected")


@dataclass
class Job:
    id: int
    kind: str
    candidate_id: int | None
    params: dict
    status: str
    owner: str | None
    lease_until: float | None
    heartbeat: float | None
    attempts: int
    max_attempts: int
    created: float
    started: float | None
    finished: float | None
    metrics: dict = field(default_factory=dict)
    error: str | None = None


_COLS = ("id, kind, candidate_id, params, status, owner, lease_until, heartbeat, attempts, "
         "max_attempts, created, started, finished, metrics, error")


def _job(r) -> Job:
    return Job(r[0], r[1], r[2], json.loads(r[3] or "{}"), r[4], r[5], r[6], r[7], r[8], r[9],
               r[10], r[11], r[12], json.loads(r[13] or "{}"), r[14])


def log(conn: sqlite3.Connection, job_id: int, line: str, now: float | None = None) -> None:
    conn.execute("INSERT INTO job_logs(job_id, time, line) VALUES (?, ?, ?)",
                 [int(job_id), _time.time() if now is None else now, str(line)])


def get(conn: sqlite3.Connection, job_id: int) -> Job:
    r = conn.execute(f"SELECT {_COLS} FROM jobs WHERE id = ?", [int(job_id)]).fetchone()
    if r is None:
        raise StoreError(f"job {job_id}: no such job")
    return _job(r)


def all_(conn: sqlite3.Connection, status: str | None = None) -> list[Job]:
    if status is not None and status not in STATUSES:
        raise StoreError(f"job status {status!r}: expected one of {', '.join(STATUSES)}")
    if status is None:
        rows = conn.execute(f"SELECT {_COLS} FROM jobs ORDER BY id").fetchall()
    else:
        rows = conn.execute(f"SELECT {_COLS} FROM jobs WHERE status = ? ORDER BY id",
                            [status]).fetchall()
    return [_job(r) for r in rows]


def logs(conn: sqlite3.Connection, job_id: int) -> list[tuple[float, str]]:
    return [(r[0], r[1]) for r in conn.execute(
        "SELECT time, line FROM job_logs WHERE job_id = ? ORDER BY id", [int(job_id)])]


def enqueue(conn: sqlite3.Connection, kind: str, candidate_id: int | None, params: dict,
            max_attempts: int) -> int:
    now = _time.time()
    cur = conn.execute(
        "INSERT INTO jobs(kind, candidate_id, params, status, attempts, max_attempts, created) "
        "VALUES (?, ?, ?, 'pending', 0, ?, ?)",
        [kind, candidate_id, json.dumps(params or {}), int(max_attempts), now])
    job_id = int(cur.lastrowid)
    log(conn, job_id, f"enqueued {kind}" + (f" for candidate {candidate_id}"
                                            if candidate_id is not None else ""), now)
    return job_id


def requeue_expired(conn: sqlite3.Connection, now: float) -> list[tuple[int, str]]:
    """Running jobs whose lease passed go back to pending, or to failed when out of attempts."""
    rows = conn.execute("SELECT id, owner, attempts, max_attempts FROM jobs "
                        "WHERE status = 'running' AND lease_until < ?", [now]).fetchall()
    out = []
    for job_id, owner, attempts, max_attempts in rows:
        if attempts >= max_attempts:
            err = f"lease of {owner} expired; attempt {attempts} of {max_attempts}, giving up"
            conn.execute("UPDATE jobs SET status = 'failed', error = ?, finished = ?, "
                         "owner = NULL, lease_until = NULL WHERE id = ?", [err, now, job_id])
            out.append((job_id, "failed"))
        else:
            err = f"lease of {owner} expired; attempt {attempts} of {max_attempts}, requeued"
            conn.execute("UPDATE jobs SET status = 'pending', owner = NULL, lease_until = NULL "
                         "WHERE id = ?", [job_id])
            out.append((job_id, "pending"))
        log(conn, job_id, err, now)
    return out


def claim(conn: sqlite3.Connection, owner: str, lease_s: float, now: float,
          kinds: list[str] | None = None) -> Job | None:
    """Atomically take the oldest pending job (inside the caller's BEGIN IMMEDIATE)."""
    requeue_expired(conn, now)
    where, args = "status = 'pending'", []
    if kinds:
        where += f" AND kind IN ({','.join('?' * len(kinds))})"
        args = list(kinds)
    r = conn.execute(
        "UPDATE jobs SET status = 'running', owner = ?, lease_until = ?, heartbeat = ?, "
        "attempts = attempts + 1, started = COALESCE(started, ?) "
        f"WHERE id = (SELECT id FROM jobs WHERE {where} ORDER BY id LIMIT 1) "
        f"RETURNING {_COLS}", [owner, now + lease_s, now, now, *args]).fetchone()
    if r is None:
        return None
    job = _job(r)
    log(conn, job.id, f"claimed by {owner} (attempt {job.attempts} of {job.max_attempts})", now)
    return job


def _check_owner(conn: sqlite3.Connection, job_id: int, owner: str | None, what: str) -> Job:
    job = get(conn, job_id)
    if job.status != "running":
        raise StoreError(f"job {job_id} is {job.status}, not running: cannot {what}")
    if owner is not None and job.owner != owner:
        raise StoreError(f"job {job_id} is held by {job.owner}, not {owner}: cannot {what}")
    return job


def heartbeat(conn: sqlite3.Connection, job_id: int, owner: str, lease_s: float,
              now: float) -> None:
    _check_owner(conn, job_id, owner, "heartbeat")
    conn.execute("UPDATE jobs SET heartbeat = ?, lease_until = ? WHERE id = ?",
                 [now, now + lease_s, int(job_id)])


def finish(conn: sqlite3.Connection, job_id: int, status: str, metrics: dict | None,
           owner: str | None, now: float, error: str | None = None) -> None:
    if status not in FINAL:
        raise StoreError(f"job status {status!r}: finish takes one of {', '.join(FINAL)}")
    _check_owner(conn, job_id, owner, f"mark it {status}")
    conn.execute("UPDATE jobs SET status = ?, metrics = ?, error = ?, finished = ?, "
                 "lease_until = NULL WHERE id = ?",
                 [status, json.dumps(metrics or {}), error, now, int(job_id)])
    log(conn, job_id, f"{status}" + (f": {error}" if error else ""), now)


def fail(conn: sqlite3.Connection, job_id: int, error: str, owner: str | None, now: float,
         requeue: bool = False) -> str:
    """Mark a running job failed, or back to pending when ``requeue`` and attempts remain."""
    job = _check_owner(conn, job_id, owner, "fail it")
    if requeue and job.attempts < job.max_attempts:
        conn.execute("UPDATE jobs SET status = 'pending', owner = NULL, lease_until = NULL, "
                     "error = ? WHERE id = ?", [error, int(job_id)])
        log(conn, job_id, f"failed, requeued: {error}", now)
        return "pending"
    finish(conn, job_id, "failed", job.metrics, owner, now, error=error)
    return "failed"


def retry(conn: sqlite3.Connection, job_id: int, now: float) -> None:
    job = get(conn, job_id)
    if job.status not in ("failed", "rejected"):
        raise StoreError(f"job {job_id} is {job.status}: only failed or rejected jobs are retried")
    conn.execute("UPDATE jobs SET status = 'pending', attempts = 0, owner = NULL, "
                 "lease_until = NULL, error = NULL, finished = NULL WHERE id = ?", [int(job_id)])
    log(conn, job_id, f"retry requested (was {job.status})", now)


def counts(conn: sqlite3.Connection) -> dict[str, int]:
    out = {s: 0 for s in STATUSES}
    for s, n in conn.execute("SELECT status, COUNT(*) FROM jobs GROUP BY status"):
        out[s] = n
    return out


class JobQueue:
    """``store.jobs``: the adaptation job queue of a store (leases, attempts, per-job log)."""

    def __init__(self, store):
        self._store = store

    def enqueue(self, kind: str, candidate_id: int | None = None, params: dict | None = None,
                max_attempts: int | None = None) -> int:
        with self._store._write("enqueue") as c:
            return enqueue(c, kind, candidate_id, params or {}, max_attempts or self._store.config.max_attempts)

    def claim(self, owner: str, kinds: list[str] | None = None, lease_s: float | None = None) -> Job | None:
        """Atomically take the oldest pending job (after requeueing expired leases), or None."""
        with self._store._write("claim") as c:
            return claim(c, owner, lease_s or self._store.config.lease_s, _time.time(), kinds)

    def heartbeat(self, job_id: int, owner: str, lease_s: float | None = None) -> None:
        """Extend the lease; StoreError if ``owner`` no longer holds the job (stop working)."""
        with self._store._write("heartbeat") as c:
            heartbeat(c, job_id, owner, lease_s or self._store.config.lease_s, _time.time())

    def finish(self, job_id: int, status: str, metrics: dict | None = None, owner: str | None = None,
               error: str | None = None) -> None:
        """End a running job as done, rejected or failed (checked against ``owner`` if given)."""
        with self._store._write("finish job") as c:
            finish(c, job_id, status, metrics, owner, _time.time(), error)

    def fail(self, job_id: int, error: str, owner: str | None = None, requeue: bool = False) -> str:
        """Mark failed (or back to pending if ``requeue`` and attempts remain); new status."""
        with self._store._write("fail job") as c:
            return fail(c, job_id, error, owner, _time.time(), requeue)

    def requeue_expired(self, now: float | None = None) -> list[tuple[int, str]]:
        """Expired leases -> pending (or failed when out of attempts); [(job_id, status)]."""
        with self._store._write("requeue") as c:
            return requeue_expired(c, _time.time() if now is None else now)

    def retry(self, job_id: int) -> None:
        """Put a failed or rejected job back to pending with a fresh attempt count."""
        with self._store._write("retry job") as c:
            retry(c, job_id, _time.time())

    def log(self, job_id: int, line: str) -> None:
        with self._store._write("job log") as c:
            get(c, job_id)
            log(c, job_id, line)

    def get(self, job_id: int) -> Job:
        return self._store._read(lambda c: get(c, job_id))

    def list(self, status: str | None = None) -> list[Job]:
        return self._store._read(lambda c: all_(c, status))

    def logs(self, job_id: int) -> list[tuple[float, str]]:
        return self._store._read(lambda c: (get(c, job_id), logs(c, job_id))[1])
