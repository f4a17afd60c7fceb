"""Keeping a long-running store's disk bounded: drop old frame rows nobody needs, then the blobs
only they named, then blob files no row names.

What is never dropped: frames kept by the reservoir or a candidate buffer (replay and adaptation
read them), and the newest frame (SQLite would hand its id out again, and a job log that names it
would then point at another frame). Rows go first, in one transaction; files are unlinked after
it commits, so a crash in between only leaves unnamed files, which the next prune removes. The
unlinks run in a second write transaction that checks each file's row again, and a writer checks
inside its own transaction that the files its rows name are whole (``Store._blob_row``), so a
file another process found as its duplicate is never left unlinked under a committed row. A file
that no row names is removed only when it is older than ``STALE_TMP_S``: a writer renames a blob
into place before the row naming it commits, and such a young file is in flight, not an orphan.
"""
from __future__ import annotations

import reprlib
import sqlite3
from pathlib import Path

from memory.blobs import STALE_TMP_S, TMP_DIR
from memory.errors import StoreError

_KEPT = ("SELECT frame_id FROM reservoir UNION SELECT frame_id FROM candidate_items "
         "UNION SELECT MAX(id) FROM frames")


def check_policy(keep_last: int | None, older_than_s: float | None) -> None:
    if keep_last is not None and (isinstance(keep_last, bool) or not isinstance(keep_last, int)
                                  or not 1 <= keep_last <= 2**62):  # SQLite integers are 64-bit
        raise StoreError(f"prune: keep-last must be a whole number in 1..2**62, got {reprlib.repr(keep_last)}")
    if older_than_s is not None and not older_than_s >= 0:
        raise StoreError(f"prune: older-than must be >= 0 seconds, got {older_than_s!r}")


def victims(conn: sqlite3.Connection, keep_last: int | None, older_than_s: float | None,
            now: float) -> list[int]:
    """Frame ids a prune would drop: outside the newest ``keep_last`` and older than
    ``older_than_s`` (both when both are given; neither given: none), never a kept one."""
    if keep_last is None and older_than_s is None:
        return []
    where, args = [f"id NOT IN ({_KEPT})"], []
    if keep_last is not None:
        where.append("id NOT IN (SELECT id FROM frames ORDER BY id DESC LIMIT ?)")
        args.append(int(keep_last))
    if older_than_s is not None:
        where.append("created < ?")
        args.append(now - float(older_than_s))
    return [r[0] for r in conn.execute(f"SELECT id FROM frames WHERE {' AND '.join(where)} ORDER BY id", args)]


def drop_frames(conn: sqlite3.Connection, ids: list[int]) -> list[tuple[str, str]]:
    """Delete frames (and their feature rows), then the blob rows no remaining row names;
    returns those blobs' (sha, ext) for the caller to unlink after commit."""
    if not ids:
        return []
    conn.execute("CREATE TEMP TABLE IF NOT EXISTS prune_ids(id INTEGER PRIMARY KEY)")
    conn.execute("DELETE FROM prune_ids")
    conn.executemany("INSERT INTO prune_ids(id) VALUES (?)", [(int(i),) for i in ids])
    shas = {r[0] for r in conn.execute(
        "SELECT rgb FROM frames WHERE id IN prune_ids AND rgb IS NOT NULL UNION "
        "SELECT x FROM frames WHERE id IN prune_ids AND x IS NOT NULL UNION "
        "SELECT sha FROM features WHERE frame_id IN prune_ids")}
    conn.execute("DELETE FROM features WHERE frame_id IN prune_ids")
    conn.execute("DELETE FROM frames WHERE id IN prune_ids")
    conn.execute("DELETE FROM prune_ids")
    still = {r[0] for r in conn.execute(
        "SELECT rgb FROM frames WHERE rgb IS NOT NULL UNION SELECT x FROM frames WHERE x IS NOT NULL "
        "UNION SELECT sha FROM features")}
    gone = sorted(shas - still)
    out = []
    for sha in gone:
        row = conn.execute("SELECT ext FROM blobs WHERE sha = ?", [sha]).fetchone()
        if row is not None:
            conn.execute("DELETE FROM blobs WHERE sha = ?", [sha])
            out.append((sha, row[0]))
    return out


def unnamed_files(root: Path, registered: set[str], now: float, min_age_s: float = STALE_TMP_S) -> list[Path]:
    """Blob files whose sha no blob row holds and that are old enough not to be in flight."""
    out = []
    if not root.is_dir():
        return out
    for shard in root.iterdir():
        if not shard.is_dir() or shard.name == TMP_DIR:
            continue
        for p in shard.iterdir():
            sha = p.name.split(".", 1)[0]
            try:
                if sha not in registered and now - p.stat().st_mtime > min_age_s:
                    out.append(p)
            except OSError:
                pass
    return out
