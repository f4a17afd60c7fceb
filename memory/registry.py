"""Bank registry: which module-set files exist, which are active, and their lineage.

A set becomes an entry only after its file is whole: the registry hashes the file at
registration (and compares with an expected hash if one is given), and ``verify`` re-hashes it
before a load, so a truncated or swapped file is refused instead of loaded. Every change bumps a
``bank_version`` counter in ``meta``; the agent polls that one integer between frames to know when
to hot-reload.
"""
from __future__ import annotations

import json
import os
import sqlite3
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from memory.blobs import normalize_ext, sha256_bytes, sha256_file, write_atomic
from memory.errors import StoreError

BANK_DIR = "bank"  # inside the store's folder: the set files the registry names

STATUSES = ("active", "retired", "rejected")


@dataclass
class BankEntry:
    id: int
    kind: str  # e.g. "fusion" (a CBAM set) or "classifier"; free text, the agent decides
    name: str
    scene: str
    version: int
    path: Path  # absolute
    sha256: str
    bytes: int
    parent: str | None  # "name@version" of the set it was initialised from
    metrics: dict = field(default_factory=dict)
    status: str = "active"
    created: float = 0.0
    job_id: int | None = None

    @property
    def ref(self) -> str:
        return f"{self.name}@{self.version}"


_COLS = "id, kind, name, scene, version, path, sha256, bytes, parent, metrics, status, created, job_id"


def _entry(root: Path, r) -> BankEntry:
    p = Path(r[5])
    return BankEntry(r[0], r[1], r[2], r[3], r[4], p if p.is_absolute() else root / p, r[6], r[7],
                     r[8], json.loads(r[9] or "{}"), r[10], r[11], r[12])


def bank_version(conn: sqlite3.Connection) -> int:
    r = conn.execute("SELECT value FROM meta WHERE key = 'bank_version'").fetchone()
    return int(r[0]) if r else 0


def _bump(conn: sqlite3.Connection) -> None:
    conn.execute("INSERT INTO meta(key, value) VALUES ('bank_version', '1') "
                 "ON CONFLICT(key) DO UPDATE SET value = CAST(value AS INTEGER) + 1")


def _stored_path(root: Path, file: Path) -> str:
    """Relative to the store when inside it (a moved store keeps working), else absolute."""
    file = file.resolve()
    try:
        return str(file.relative_to(root.resolve()))
    except ValueError:
        return str(file)


def hash_file(file: str | Path, expected: str | None = None) -> tuple[str, int]:
    """(sha256, bytes) of a file that must exist, be non-empty and match ``expected`` if given."""
    file = Path(file)
    if not file.is_file():
        raise StoreError(f"{file}: set file missing")
    size = file.stat().st_size
    if size == 0:
        raise StoreError(f"{file}: set file is empty")
    sha = sha256_file(file)
    if expected is not None and sha != expected:
        raise StoreError(f"{file}: sha256 {sha[:12]} does not match expected {expected[:12]}")
    return sha, size


def entries(conn: sqlite3.Connection, root: Path, name: str | None = None,
            status: str | None = None, kind: str | None = None) -> list[BankEntry]:
    where, args = [], []
    for col, val in (("name", name), ("status", status), ("kind", kind)):
        if val is not None:
            where.append(f"{col} = ?")
            args.append(val)
    sql = f"SELECT {_COLS} FROM bank" + (" WHERE " + " AND ".join(where) if where else "")
    return [_entry(root, r) for r in conn.execute(sql + " ORDER BY kind, name, version", args)]


def get(conn: sqlite3.Connection, root: Path, name: str, version: int | None = None) -> BankEntry:
    """One entry; without ``version`` the active one, else the newest."""
    found = entries(conn, root, name=name)
    if version is not None:
        found = [e for e in found if e.version == version]
    if not found:
        raise StoreError(f"bank: no set {name!r}" + (f" version {version}" if version else ""))
    active = [e for e in found if e.status == "active"]
    return (active or found)[-1]


def register(conn: sqlite3.Connection, root: Path, name: str, file: Path, sha: str, size: int,
             kind: str, scene: str | None, version: int | None, parent: str | None,
             metrics: dict | None, status: str, job_id: int | None) -> BankEntry:
    """Insert an entry inside the caller's transaction (the file is already hashed)."""
    if status not in STATUSES:
        raise StoreError(f"bank status {status!r}: expected one of {', '.join(STATUSES)}")
    other = conn.execute("SELECT kind FROM bank WHERE name = ? AND kind != ? LIMIT 1",
                         [name, kind]).fetchone()
    if other:
        raise StoreError(f"bank: name {name!r} is already a {other[0]} set, not {kind}")
    now = _time.time()
    if job_id is not None:
        r = conn.execute(f"SELECT {_COLS} FROM bank WHERE job_id = ? AND kind = ?",
                         [job_id, kind]).fetchone()
        if r is not None:  # a re-run of a job that registered before it died: no duplicate
            old = _entry(root, r)
            try:
                hash_file(old.path, old.sha256)
                return old
            except StoreError:  # its file was replaced by the re-run: point the entry at it
                conn.execute("UPDATE bank SET path = ?, sha256 = ?, bytes = ?, metrics = ? "
                             "WHERE id = ?", [_stored_path(root, file), sha, size,
                                              json.dumps(metrics or {}), old.id])
                _bump(conn)
                return get(conn, root, old.name, old.version)
    last = conn.execute("SELECT MAX(version) FROM bank WHERE name = ?", [name]).fetchone()[0]
    if version is None:
        version = (last or 0) + 1
    elif conn.execute("SELECT 1 FROM bank WHERE name = ? AND version = ?",
                      [name, version]).fetchone():
        raise StoreError(f"bank: {name}@{version} is already registered")
    if status == "active":  # one active version per name: the new one replaces the old
        conn.execute("UPDATE bank SET status = 'retired' WHERE name = ? AND status = 'active'",
                     [name])
    conn.execute(
        "INSERT INTO bank(kind, name, scene, version, path, sha256, bytes, parent, metrics, "
        "status, created, job_id) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        [kind, name, scene or name, int(version), _stored_path(root, file), sha, size, parent,
         json.dumps(metrics or {}), status, now, job_id])
    _bump(conn)
    return get(conn, root, name, version)


def set_status(conn: sqlite3.Connection, root: Path, name: str, version: int | None,
               status: str) -> list[BankEntry]:
    """Set the status of one version (or, without version, of every active version)."""
    if status not in STATUSES:
        raise StoreError(f"bank status {status!r}: expected one of {', '.join(STATUSES)}")
    if version is None:
        targets = [e for e in entries(conn, root, name=name) if e.status == "active"]
        if not targets:
            raise StoreError(f"bank: set {name!r} has no active version")
    else:
        targets = [get(conn, root, name, version)]
    if status == "active":
        conn.execute("UPDATE bank SET status = 'retired' WHERE name = ? AND status = 'active'",
                     [name])
    for e in targets:
        conn.execute("UPDATE bank SET status = ? WHERE id = ?", [status, e.id])
    _bump(conn)
    return [get(conn, root, e.name, e.version) for e in targets]


def rename(conn: sqlite3.Connection, old: str, new: str) -> int:
    if not new or any(c in new for c in "@/\\ ") or new.startswith("."):
        raise StoreError(f"bank: {new!r} is not a valid set name (no spaces, '@' or '/')")
    if conn.execute("SELECT 1 FROM bank WHERE name = ?", [new]).fetchone():
        raise StoreError(f"bank: a set named {new!r} already exists")
    n = conn.execute("UPDATE bank SET scene = CASE WHEN scene = name THEN ? ELSE scene END, "
                     "name = ? WHERE name = ?", [new, new, old]).rowcount
    if n == 0:
        raise StoreError(f"bank: no set {old!r}")
    # an exact, case-sensitive prefix: LIKE would take '_' and '%' in a name as wildcards and ignore case
    prefix = f"{old}@"
    conn.execute("UPDATE bank SET parent = ? || substr(parent, ?) WHERE substr(parent, 1, ?) = ?",
                 [new, len(old) + 1, len(prefix), prefix])
    _bump(conn)
    return n


def verify(entry: BankEntry) -> Path:
    """The entry's file path after re-hashing it; StoreError if missing or changed."""
    if not os.path.isfile(entry.path):
        raise StoreError(f"bank {entry.ref}: file missing: {entry.path}")
    if sha256_file(entry.path) != entry.sha256:
        raise StoreError(f"bank {entry.ref}: file changed since registration (sha256 mismatch): "
                         f"{entry.path}")
    return entry.path


def counts(conn: sqlite3.Connection) -> dict[str, int]:
    out = {s: 0 for s in STATUSES}
    for s, n in conn.execute("SELECT status, COUNT(*) FROM bank GROUP BY status"):
        out[s] = n
    return out


class BankRegistry:
    """``store.bank``: the module bank's registry (versioned, hashed set files; atomic entries)."""

    def __init__(self, store):
        self._store = store

    @property
    def dir(self) -> Path:
        """Where the agent should write set files (paths inside the store are kept relative)."""
        return self._store.root / BANK_DIR

    def save_file(self, data: bytes, name: str, ext: str = ".safetensors") -> Path:
        """Write a set file into ``dir`` atomically, named by name and content hash, so a re-run
        never overwrites a file an entry already points to. Register it afterwards."""
        path = self.dir / f"{name}-{sha256_bytes(data)[:16]}{normalize_ext(ext)}"
        write_atomic(path, data, fsync=True)
        return path

    def register(self, name: str, file: str | Path, version: int | None = None, parent: str | None = None,
                 metrics: dict | None = None, status: str = "active", kind: str = "fusion",
                 scene: str | None = None, sha256: str | None = None, job_id: int | None = None,
                 owner: str | None = None,
                 precondition: Callable[[list[BankEntry]], None] | None = None) -> BankEntry:
        """Register a whole set file (hashed now; ``sha256`` if given must match).

        ``version`` defaults to the next for ``name``; an ``active`` entry retires the previous
        active version of the same name. With ``job_id`` (and ``owner``, checked against the
        job's lease) a job registers at most one entry per ``kind``: a re-run after a crash gets
        the existing entry back instead of a duplicate. ``precondition`` is called with the
        active entries of ``kind`` inside the same transaction and may raise to refuse (optimistic
        concurrency: "nobody registered what I did not build on"). Bumps ``version()``.
        """
        from memory.jobs import _check_owner

        s, file = self._store, Path(file)
        sha, size = hash_file(file, sha256)
        with s._write("register set") as c:
            if owner is not None and job_id is not None:
                _check_owner(c, job_id, owner, "register a set")
            if precondition is not None:
                precondition(entries(c, s.root, status="active", kind=kind))
            return register(c, s.root, name, file, sha, size, kind, scene, version, parent, metrics, status, job_id)

    def active(self, kind: str | None = None) -> list[BankEntry]:
        return self._store._read(lambda c: entries(c, self._store.root, status="active", kind=kind))

    def list(self, name: str | None = None, status: str | None = None, kind: str | None = None) -> list[BankEntry]:
        return self._store._read(lambda c: entries(c, self._store.root, name, status, kind))

    def entry(self, name: str, version: int | None = None) -> BankEntry:
        """One entry: ``version``, else the active one, else the newest."""
        return self._store._read(lambda c: get(c, self._store.root, name, version))

    def set_status(self, name: str, version: int | None, status: str) -> list[BankEntry]:
        """Retire / reject / re-activate a version (all active ones when ``version`` is None)."""
        with self._store._write("set status") as c:
            return set_status(c, self._store.root, name, version, status)

    def rename(self, old: str, new: str) -> int:
        """Rename every version of a set (and its scene when it was the name); entries changed."""
        with self._store._write("rename set") as c:
            return rename(c, old, new)

    def version(self) -> int:
        """A counter bumped by every bank change: poll it between frames for hot reload."""
        return self._store._read(bank_version)

    @staticmethod
    def verify(entry: BankEntry) -> Path:
        """Re-hash an entry's file before loading it; returns its path (StoreError on mismatch)."""
        return verify(entry)
