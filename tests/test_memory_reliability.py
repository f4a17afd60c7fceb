"""Replay store reliability, done for real: kill -9 mid-write, kill -9 a lease holder, concurrent
writers and CLI readers, and bad input that must change nothing."""
from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from memory import Store, StoreConfig, StoreError
from memory.registry import BankRegistry

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]

WRITER = """
import sys, numpy as np
from memory import Store
s = Store.open(sys.argv[1])
rng = np.random.default_rng(int(sys.argv[2]))
i = 0
while True:
    rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    x = rng.integers(0, 255, (48, 64), dtype=np.uint8)
    fid = s.log_frame("d", i, i / 10, "day", {"day": 1.0}, 0.0, False, "day", rgb=rgb, x=x,
                      features={"pooled": rng.normal(size=64)})
    print(fid, flush=True)  # printed only after log_frame returned
    s.reservoir.offer("day", fid, rng.normal(size=8))
    i += 1
"""


def child(script: str, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([PY, "-c", script, *map(str, args)], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def kill9(p: subprocess.Popen) -> tuple[str, str]:
    """Read the rest through p.stdout, not communicate(): communicate() reads the raw pipe and
    drops lines that an earlier readline() already pulled into the text buffer."""
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=20)
    out, err = p.stdout.read(), p.stderr.read()
    assert p.returncode == -signal.SIGKILL
    return out, err


@pytest.mark.parametrize("fsync", [True, False])
def test_kill9_mid_write_loses_no_returned_frame(tmp_path, fsync):
    """fsync=False too: surviving a process crash must not depend on fsync (only power loss)."""
    root = tmp_path / "agent"
    Store.open(root, config=StoreConfig(fsync=fsync)).close()
    returned: list[int] = []
    rnd = random.Random(0)
    for round_ in range(3):
        p = child(WRITER, root, round_)
        want = 15 + 10 * round_
        got = []
        while len(got) < want:
            line = p.stdout.readline()
            assert line, p.stderr.read()
            got.append(int(line))
        time.sleep(rnd.uniform(0, 0.01))  # land somewhere inside the next write
        out, _ = kill9(p)
        got += [int(v) for v in out.split()]
        returned += got
    with Store.open(root) as s:
        present = {f.id for f in s.frames()}
        assert set(returned) <= present  # every frame whose insert returned is there
        assert len(present) - len(returned) <= 3  # at most one committed-but-unprinted per kill
        assert s.integrity_check() == "ok"
        assert s.db.execute("PRAGMA foreign_key_check").fetchall() == []
        assert s.verify_blobs() == []  # no row names a missing or partial blob
        seen = s.reservoir.counts()["day"]["seen"]
        assert len(returned) - 3 <= seen <= len(present)
        assert all(it.frame_id in present for it in s.reservoir.items())
        last = s.frames()[-1]
        assert s.get_image(last.rgb).shape == (48, 64, 3)  # readable after the crash
        s.log_frame("d", 999, 99.9, "day", None, 0.0, False, "day")  # and writable


WORKER = """
import sys, time
from memory import Store
s = Store.open(sys.argv[1], create=False)
job = s.jobs.claim("worker-A")
path = s.bank.save_file(b"set bytes from worker A", "new")
e = s.bank.register("new-1", path, job_id=job.id, owner="worker-A", parent="agnostic@1",
                   metrics={"map50": 0.4})
print(job.id, e.id, job.lease_until, flush=True)
time.sleep(60)  # dies here holding the lease, before finish()
"""


def test_kill9_worker_lease_expires_job_runs_once(tmp_path):
    root = tmp_path / "agent"
    with Store.open(root, config=StoreConfig(lease_s=1.0)) as s:
        job_id = s.jobs.enqueue("adapt", None, {"steps": 10})
    p = child(WORKER, root)
    line = p.stdout.readline()
    assert line, p.stderr.read()
    jid, entry_id, lease_until = line.split()
    assert int(jid) == job_id
    kill9(p)
    with Store.open(root) as s:
        if time.time() < float(lease_until) - 0.1:
            assert s.jobs.claim("worker-B") is None  # lease still held by the dead worker
        deadline = time.time() + 15
        job = None
        while job is None and time.time() < deadline:
            job = s.jobs.claim("worker-B")
            time.sleep(0.05)
        assert job is not None and job.id == job_id and job.attempts == 2
        assert time.time() >= float(lease_until)
        # the re-run registers again: it gets the entry back, no duplicate
        path = s.bank.save_file(b"set bytes from worker B", "new")
        e = s.bank.register("new-1", path, job_id=job.id, owner="worker-B")
        assert e.id == int(entry_id)
        s.jobs.finish(job.id, "done", {"map50": 0.41}, owner="worker-B")
        assert len(s.bank.list()) == 1 and [x.ref for x in s.bank.active()] == ["new-1@1"]
        assert BankRegistry.verify(s.bank.active()[0])
        assert s.jobs.get(job_id).status == "done" and s.jobs.claim("worker-C") is None
        with pytest.raises(StoreError, match="not running"):
            s.jobs.finish(job_id, "done", owner="worker-A")  # the dead owner cannot finish twice
        with pytest.raises(StoreError):
            s.jobs.heartbeat(job_id, "worker-A")
        lines = [line for _, line in s.jobs.logs(job_id)]
        assert any("lease of worker-A expired" in ln for ln in lines)


CONC_WRITER = """
import sys, time, numpy as np
from memory import Store
s = Store.open(sys.argv[1], create=False)
rng = np.random.default_rng(0)
ids, t0 = [], time.time()
while time.time() - t0 < float(sys.argv[2]):
    fid = s.log_frame("d", len(ids), len(ids) / 10, "day", None, 0.0, len(ids) % 5 == 0, "day",
                      rgb=rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
                      x=rng.integers(0, 255, (32, 32), dtype=np.uint8))
    s.reservoir.offer("day", fid, rng.normal(size=4))
    ids.append(fid)
print(" ".join(map(str, ids)))
"""

CONC_JOBS = """
import sys, time
from memory import Store
s = Store.open(sys.argv[1], create=False)
n, t0 = 0, time.time()
while time.time() - t0 < float(sys.argv[2]):
    s.jobs.enqueue("adapt", None, {"n": n})
    j = s.jobs.claim("w")
    s.jobs.heartbeat(j.id, "w")
    s.jobs.log(j.id, "step")
    s.jobs.finish(j.id, "done", {"n": n}, owner="w")
    n += 1
print(n)
"""

CONC_READER = """
import contextlib, io, json, sys, time
from adapt.cli import main
from memory import Store
counts, t0 = [], time.time()
while time.time() - t0 < float(sys.argv[2]):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        main(["memory", "stats", sys.argv[1], "--json"])
        main(["jobs", "list", sys.argv[1], "--json"])
    stats = json.loads(buf.getvalue().splitlines()[0])
    with Store.open(sys.argv[1], readonly=True) as r:
        frames = r.frames(since_id=max(0, stats["frames"] - 20))
        r.bank.version()
    counts.append(stats["frames"])
assert counts == sorted(counts), counts
print(len(counts), counts[-1])
"""


def test_concurrent_writers_and_cli_readers(tmp_path):
    root = tmp_path / "agent"
    Store.open(root).close()
    secs = 3.0
    procs = [child(CONC_WRITER, root, secs), child(CONC_JOBS, root, secs),
             child(CONC_READER, root, secs), child(CONC_READER, root, secs)]
    results = [p.communicate(timeout=60) for p in procs]
    for p, (out, err) in zip(procs, results):
        assert p.returncode == 0, err
        assert "locked" not in err and "busy" not in err, err
    ids = [int(v) for v in results[0][0].split()]
    n_jobs = int(results[1][0])
    reads = [int(r[0].split()[0]) for r in results[2:]]
    assert len(ids) > 20 and n_jobs > 5 and min(reads) >= 3
    with Store.open(root, readonly=True) as s:
        assert [f.id for f in s.frames()] == ids  # no lost (or extra) row
        assert s.stats()["jobs"]["done"] == n_jobs
        assert s.reservoir.counts()["day"]["seen"] == len(ids)


# ----------------------------------------------------------------------------- bad input


def snapshot(root: Path) -> dict[str, tuple[str, int]]:
    """Content hash and mtime of every file (SQLite's -wal/-shm sidecars aside)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not p.name.endswith(("-wal", "-shm")):
            out[str(p.relative_to(root))] = (hashlib.sha256(p.read_bytes()).hexdigest(),
                                             p.stat().st_mtime_ns)
    return out


def rgbx(*args) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "adapt", *map(str, args)], cwd=REPO, text=True,
                          capture_output=True, timeout=60)


def assert_one_line_error(r: subprocess.CompletedProcess, *words: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("rgbx: error:"), r
    for w in words:
        assert w in lines[0], lines[0]


@pytest.fixture
def small_store(tmp_path):
    root = tmp_path / "agent"
    rng = np.random.default_rng(0)
    with Store.open(root) as s:
        cid = s.candidates.open(0.0)
        for i in range(2):
            fid = s.log_frame("d", i, float(i), "fog", None, 0.9, True, "agnostic",
                              rgb=rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                              x=rng.integers(0, 255, (16, 16), dtype=np.uint8))
            s.candidates.add(cid, fid, float(i))
        s.bank.register("new-1", s.bank.save_file(b"weights", "new-1"))
        frame = s.frame(1)
        paths = s.blob_path(frame.rgb), s.blob_path(frame.x)
    return root, cid, paths


def test_corrupt_and_missing_blob(small_store, tmp_path):
    root, cid, (rgb_path, x_path) = small_store
    original = rgb_path.read_bytes()
    data = bytearray(original)
    data[len(data) // 2] ^= 0xFF
    rgb_path.write_bytes(bytes(data))
    before = snapshot(root)
    r = rgbx("memory", "export-candidate", root, cid, "--out", tmp_path / "exp")
    assert_one_line_error(r, "corrupt", "sha256 mismatch", rgb_path.name)
    assert not (tmp_path / "exp").exists() and not list(tmp_path.glob(".exp.tmp-*"))
    r = rgbx("memory", "stats", root, "--check")
    assert r.returncode == 1 and "sha256 mismatch" in r.stdout
    assert snapshot(root) == before
    rgb_path.write_bytes(original)
    x_path.unlink()
    before = snapshot(root)
    r = rgbx("memory", "export-candidate", root, cid, "--out", tmp_path / "exp")
    assert_one_line_error(r, "missing", x_path.name)
    assert snapshot(root) == before and not (tmp_path / "exp").exists()


def test_newer_schema_refused_and_untouched(small_store):
    root, _, _ = small_store
    conn = sqlite3.connect(root / "store.db")
    conn.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    before = snapshot(root)
    for args in (("memory", "stats", root), ("jobs", "list", root, "--json"),
                 ("bank", "retire", root, "new-1")):
        assert_one_line_error(rgbx(*args), "schema version 99 is newer")
    with pytest.raises(StoreError, match="newer"):
        Store.open(root)
    assert snapshot(root) == before


def test_not_sqlite_or_not_a_store(tmp_path):
    bogus = tmp_path / "bogus"
    bogus.mkdir()
    (bogus / "store.db").write_bytes(b"this is not a database, just text\n" * 10)
    plain = tmp_path / "notes.txt"
    plain.write_text("hello")
    before, before_plain = snapshot(bogus), plain.read_bytes()
    assert_one_line_error(rgbx("memory", "stats", bogus), "not a SQLite database")
    assert_one_line_error(rgbx("bank", "list", bogus / "store.db"), "not a SQLite database")
    assert_one_line_error(rgbx("jobs", "retry", bogus, 1), "not a SQLite database")
    assert_one_line_error(rgbx("memory", "stats", plain), "not a store")
    assert_one_line_error(rgbx("memory", "stats", tmp_path / "nowhere"), "not a store")
    with pytest.raises(StoreError, match="not a SQLite database"):
        Store.open(bogus)
    assert snapshot(bogus) == before and plain.read_bytes() == before_plain
    assert not (tmp_path / "nowhere").exists()  # a read command never creates a store
    other = sqlite3.connect(tmp_path / "other.db")
    other.execute("CREATE TABLE t(a)")
    other.commit()
    other.close()
    (tmp_path / "o").mkdir()
    (tmp_path / "other.db").rename(tmp_path / "o" / "store.db")
    assert_one_line_error(rgbx("memory", "stats", tmp_path / "o"), "not an rgbx store")


def test_mismatched_labels_change_nothing(small_store, tmp_path):
    root, cid, _ = small_store
    with Store.open(root, readonly=True) as s:
        out = s.candidates.export(cid, tmp_path / "exp")
    coco = json.loads((out / "annotations.json").read_text())
    coco["annotations"] = [{"id": 1, "image_id": coco["images"][0]["id"], "category_id": 1,
                            "bbox": [1, 1, 4, 4]}]
    coco["images"][1]["file_name"] = "someone_else.png"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(coco))
    before = snapshot(root)
    assert_one_line_error(rgbx("memory", "import-labels", root, cid, bad), "file_name",
                          "nothing imported")
    (tmp_path / "junk.json").write_text("{not json")
    assert_one_line_error(rgbx("memory", "import-labels", root, cid, tmp_path / "junk.json"),
                          "not valid JSON")
    assert snapshot(root) == before
    with Store.open(root, readonly=True) as s:
        assert s.stats()["annotated"] == 0


def test_processes_creating_one_store_at_once(tmp_path):
    root = tmp_path / "agent"
    script = ("import sys\nfrom memory import Store\ns = Store.open(sys.argv[1])\n"
              "print(s.jobs.enqueue('adapt'))\n")
    procs = [child(script, root) for _ in range(3)]
    results = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [r[1] for r in results]
    assert sorted(int(r[0]) for r in results) == [1, 2, 3]
    with Store.open(root, readonly=True) as s:
        assert s.integrity_check() == "ok" and len(s.jobs.list()) == 3


CLAIMER = """
import os, sys, time
from memory import Store
s = Store.open(sys.argv[1], create=False)
print("ready", flush=True)
while not os.path.exists(sys.argv[3]):  # start together, so the claims really race
    time.sleep(0.005)
got = []
while True:
    j = s.jobs.claim(sys.argv[2])
    if j is None:
        break
    time.sleep(0.003)  # a little work while holding the job
    s.jobs.finish(j.id, "done", owner=sys.argv[2])
    got.append(j.id)
print(" ".join(map(str, got)))
"""


def test_two_workers_never_claim_the_same_job(tmp_path):
    root = tmp_path / "agent"
    n = 150
    with Store.open(root) as s:
        for k in range(n):
            s.jobs.enqueue("adapt", None, {"k": k})
    go = tmp_path / "go"
    procs = [child(CLAIMER, root, f"w{k}", go) for k in range(3)]
    for p in procs:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
    go.touch()
    results = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [r[1] for r in results]
    claimed = [[int(v) for v in r[0].split()] for r in results]
    flat = [j for c in claimed for j in c]
    assert sorted(flat) == list(range(1, n + 1))  # each job exactly once
    assert sum(1 for c in claimed if c) >= 2  # the workers did compete
    with Store.open(root, readonly=True) as s:
        assert all(j.attempts == 1 and j.status == "done" for j in s.jobs.list())


def test_a_failed_blob_batch_leaves_no_file_and_no_row(tmp_path, monkeypatch):
    """put_many fsyncs a frame's blobs after writing them all: a failure in that pass removes
    every temporary file, renames none, and the frame's row is never written."""
    st = Store.open(tmp_path / "s")
    calls = []

    def flaky(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(5, "injected I/O error")
    monkeypatch.setattr(os, "fsync", flaky)
    rgb = np.full((8, 8, 3), 7, np.uint8)
    with pytest.raises(OSError, match="injected"):
        st.log_frame("d", 0, 0.0, "day", None, 0.0, True, "day", rgb=rgb, x=rgb[..., 0],
                     features={"pooled": np.ones(4, np.float32)})
    monkeypatch.undo()
    assert [p for p in (tmp_path / "s" / "blobs").rglob("*") if p.is_file()] == []
    assert st.frame_count() == 0
    fid = st.log_frame("d", 0, 0.0, "day", None, 0.0, True, "day", rgb=rgb, x=rgb[..., 0])
    assert np.array_equal(st.get_image(st.frame(fid).rgb), rgb)  # the next try writes it whole
    st.close()


def test_a_duplicate_unlinked_by_a_prune_before_its_row_commits_is_written_again(tmp_path, monkeypatch):
    """A writer finds a blob's file in place and skips it; a prune in another process unlinks that
    file before the writer's transaction: the writer checks under its lock and writes it again."""
    rgb = np.full((8, 8, 3), 9, np.uint8)
    with Store.open(tmp_path / "s") as st:
        sha = st.put_image(rgb)
        path = st.blob_path(sha)
        put_many = st.blobs.put_many

        calls = []

        def then_pruned(items):
            out = put_many(items)
            if not calls:  # the other process's prune, between the two steps (once)
                path.unlink(missing_ok=True)
            calls.append(items)
            return out
        monkeypatch.setattr(st.blobs, "put_many", then_pruned)
        fid = st.log_frame("d", 0, 0.0, "day", None, 0.0, True, "day", rgb=rgb, x=rgb[..., 0])
        monkeypatch.undo()
        assert np.array_equal(st.get_image(st.frame(fid).rgb), rgb)  # whole again, not missing


def test_prune_leaves_a_file_a_writer_named_after_its_first_transaction(tmp_path):
    with Store.open(tmp_path / "s") as st:
        named = st.blob_path(st.put_blob(b"named again", ".bin"))
        orphan = named.parent / ("0" * 64 + ".bin")
        orphan.write_bytes(b"nobody")
        assert st._unlink_unnamed([named, orphan]) == len(b"nobody")
        assert named.is_file() and not orphan.exists()
