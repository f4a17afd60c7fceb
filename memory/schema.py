"""The store's tables and their forward migrations.

A store records its schema version in ``meta``; opening runs every migration above that version in
one transaction, so a crash mid-migration leaves the old version intact. A store written by a newer
rgbx (version above ``SCHEMA_VERSION``) is refused before anything is touched: an old reader cannot
know what a newer schema means.
"""
from __future__ import annotations

from typing import Callable

from sqlite_utils import Database

SCHEMA_VERSION = 2


def _v1(db: Database) -> None:
    """The core tables: frames, blobs, features, reservoir, candidates, jobs, bank."""
    db["meta"].create({"key": str, "value": str}, pk="key")
    db["blobs"].create({"sha": str, "ext": str, "bytes": int, "created": float}, pk="sha",
                       not_null=["ext", "bytes"])
    db["frames"].create(
        {"id": int, "drive": str, "frame_index": int, "time": float, "predicted_scene": str,
         "probs": str, "novelty": float, "flagged": int, "chosen_set": str, "rgb": str, "x": str,
         "width": int, "height": int, "detections": str, "labels": str, "true_scene": str,
         "created": float},
        pk="id", foreign_keys=[("rgb", "blobs", "sha"), ("x", "blobs", "sha")],
        not_null=["flagged", "created"])
    db["frames"].create_index(["drive", "frame_index"])
    db["frames"].create_index(["flagged"])
    db["features"].create(
        {"frame_id": int, "name": str, "sha": str, "shape": str, "dtype": str},
        pk=("frame_id", "name"),
        foreign_keys=[("frame_id", "frames", "id"), ("sha", "blobs", "sha")],
        not_null=["sha"])
    db["reservoir_scenes"].create({"scene": str, "seen": int, "capacity": int}, pk="scene",
                                  not_null=["seen", "capacity"])
    db["reservoir"].create(
        {"scene": str, "slot": int, "frame_id": int, "features": bytes, "offered_n": int},
        pk=("scene", "slot"),
        foreign_keys=[("scene", "reservoir_scenes", "scene"), ("frame_id", "frames", "id")],
        not_null=["frame_id", "offered_n"])
    db["candidates"].create(
        {"id": int, "status": str, "opened": float, "t_first": float, "t_last": float,
         "count": int, "seen": int, "capacity": int, "closed": float, "info": str},
        pk="id", not_null=["status", "count", "seen", "capacity"])
    db["candidate_items"].create(
        {"candidate_id": int, "frame_id": int, "time": float, "features": bytes},
        pk=("candidate_id", "frame_id"),
        foreign_keys=[("candidate_id", "candidates", "id"), ("frame_id", "frames", "id")])
    db["candidate_items"].create_index(["candidate_id", "time"])
    db["jobs"].create(
        {"id": int, "kind": str, "candidate_id": int, "params": str, "status": str, "owner": str,
         "lease_until": float, "heartbeat": float, "attempts": int, "max_attempts": int,
         "created": float, "started": float, "finished": float, "metrics": str, "error": str},
        pk="id", foreign_keys=[("candidate_id", "candidates", "id")],
        not_null=["kind", "status", "attempts", "max_attempts"])
    db["jobs"].create_index(["status"])
    db["job_logs"].create({"id": int, "job_id": int, "time": float, "line": str}, pk="id",
                          foreign_keys=[("job_id", "jobs", "id")])
    db["job_logs"].create_index(["job_id"])
    db["bank"].create(
        {"id": int, "kind": str, "name": str, "scene": str, "version": int, "path": str,
         "sha256": str, "bytes": int, "parent": str, "metrics": str, "status": str,
         "created": float, "job_id": int},
        pk="id", foreign_keys=[("job_id", "jobs", "id")],
        not_null=["kind", "name", "version", "path", "sha256", "status"])
    db["bank"].create_index(["kind", "name", "version"], unique=True)
    # one entry per (job, kind): a job re-run after a crash finds its entry instead of adding one
    db.execute("CREATE UNIQUE INDEX idx_bank_job_kind ON bank(job_id, kind) "
               "WHERE job_id IS NOT NULL")


def _v2(db: Database) -> None:
    """Imported annotations live beside (not over) the stream's own ground truth."""
    db["frames"].add_column("annotations", str)
    db["frames"].add_column("annotated", float)


# MIGRATIONS[i] takes a store from version i to i + 1.
MIGRATIONS: list[Callable[[Database], None]] = [_v1, _v2]
assert len(MIGRATIONS) == SCHEMA_VERSION


def read_version(db: Database) -> int | None:
    """The store's schema version, 0 for an empty database, None for a non-store database."""
    names = set(db.table_names())
    if not names:
        return 0
    if "meta" not in names:
        return None
    row = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
    return int(row[0]) if row else None


def migrate(db: Database, target: int = SCHEMA_VERSION) -> int:
    """Apply the migrations from the store's version up to ``target`` in one transaction.

    The caller must hold no open transaction; returns the version reached.
    """
    db.conn.execute("BEGIN IMMEDIATE")
    try:
        current = read_version(db) or 0
        for v in range(current, target):
            MIGRATIONS[v](db)
        if target > current:
            db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES ('schema_version', ?)",
                       [str(target)])
        db.conn.execute("COMMIT")
    except BaseException:
        db.conn.execute("ROLLBACK")
        raise
    return max(current, target)
