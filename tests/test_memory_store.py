"""Replay store: API behaviour that the agent relies on (blobs, frames, candidates, jobs, bank,
annotation round trip, migration, CLI tables)."""
from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
from typer.testing import CliRunner

from adapt.cli import app
from memory import Store, StoreConfig, StoreError
from memory.blobs import PNG_FILTERS, decode_png, encode_png
from memory.candidates import choose_evict
from memory.schema import SCHEMA_VERSION, migrate
from sqlite_utils import Database

RNG = np.random.default_rng(0)


def pair(h=24, w=32, seed=0):
    r = np.random.default_rng(seed)
    return r.integers(0, 255, (h, w, 3), dtype=np.uint8), r.integers(0, 255, (h, w), dtype=np.uint8)


@pytest.fixture
def store(tmp_path):
    s = Store.open(tmp_path / "agent", config=StoreConfig(reservoir_capacity=4,
                                                          candidate_capacity=5, lease_s=5))
    yield s
    s.close()


def log(s, i, flagged=False, images=True, **kw):
    rgb, x = pair(seed=i)
    return s.log_frame("d0", i, i / 10, "day", {"day": 0.9, "night": 0.1}, 0.1 * i, flagged,
                       "day", rgb=rgb if images else None, x=x if images else None,
                       features={"pooled": np.full(8, i, np.float32)}, **kw)


def test_blobs_dedupe_roundtrip_and_verify(store):
    a = store.put_blob(b"hello", "bin")
    assert store.put_blob(b"hello", ".bin") == a
    assert store.stats()["blobs"] == 1 and store.get_blob(a) == b"hello"
    arr = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    got = store.get_array(store.put_array(arr))
    assert got.dtype == np.float16 and np.allclose(got, arr, atol=1e-3)
    assert store.get_array(store.put_array(arr, half=False)).dtype == np.float32
    rgb, _ = pair()
    assert np.array_equal(store.get_image(store.put_image(rgb)), rgb)  # RGB order kept
    store.blob_path(a).write_bytes(b"hellO")
    with pytest.raises(StoreError, match="sha256 mismatch"):
        store.get_blob(a)
    store.blob_path(a).unlink()
    with pytest.raises(StoreError, match="missing"):
        store.get_blob(a)
    with pytest.raises(StoreError, match="not in this store"):
        store.get_blob("0" * 64)


@pytest.mark.parametrize("name", sorted(PNG_FILTERS))
def test_every_png_filter_is_lossless(name):
    rgb, x = pair(seed=7)
    for img in (rgb, x):
        assert np.array_equal(decode_png(encode_png(img, row_filter=name)), img)


@pytest.mark.parametrize("name", ["all", "up"])
def test_a_store_encodes_with_its_configured_filter(tmp_path, name):
    rgb, _ = pair(seed=8)
    with Store.open(tmp_path / "s", config=StoreConfig(png_filter=name)) as st:
        assert st.get_blob(st.put_image(rgb)) == encode_png(rgb, row_filter=name)


def test_an_unknown_png_filter_is_refused(tmp_path):
    with pytest.raises(StoreError, match="png_filter 'fastest'"):
        StoreConfig(png_filter="fastest")
    with pytest.raises(StoreError, match="png filter 'fastest'"):
        encode_png(pair()[0], row_filter="fastest")


def test_a_store_saved_before_png_filter_keeps_what_it_wrote(tmp_path):
    with Store.open(tmp_path / "s") as st:
        assert st.config.png_filter == "up"  # a new store: one row filter
        saved = json.loads(st.conn.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()[0])
        del saved["png_filter"]
        st.conn.execute("UPDATE meta SET value = ? WHERE key = 'config'", [json.dumps(saved)])
    with Store.open(tmp_path / "s") as st:
        assert st.config.png_filter == "all"  # libpng's adaptive filters, as before the key


def test_log_frame_fields_features_and_queries(store):
    det = {"boxes": np.array([[1.23456, 2, 3, 4]]), "scores": np.array([0.98765]),
           "classes": np.array([2])}
    fid = log(store, 3, flagged=True, detections=det, labels={"boxes": [[0, 0, 5, 5]],
                                                               "labels": [1]}, true_scene="fog")
    f = store.frame(fid)
    assert (f.drive, f.frame_index, f.time, f.flagged, f.true_scene) == ("d0", 3, 0.3, True, "fog")
    assert (f.width, f.height) == (32, 24) and f.probs == {"day": 0.9, "night": 0.1}
    assert f.detections == {"boxes": [[1.235, 2.0, 3.0, 4.0]], "scores": [0.988], "classes": [2]}
    boxes, labels = f.boxes_labels()
    assert boxes.shape == (1, 4) and labels.tolist() == [1]
    assert np.array_equal(store.get_image(f.x), pair(seed=3)[1])
    assert store.get_features(fid)["pooled"].tolist() == [3.0] * 8
    store.put_features(fid, {"p3": np.ones((2, 4, 4), np.float32)})
    assert store.get_features(fid, ["p3"])["p3"].shape == (2, 4, 4)
    with pytest.raises(StoreError, match="no cached feature"):
        store.get_features(fid, ["p9"])
    f4 = log(store, 4)
    assert store.feature_batch([f4, fid], "pooled")[:, 0].tolist() == [4.0, 3.0]
    with pytest.raises(StoreError, match="no cached feature 'p3'"):
        store.feature_batch([fid, f4], "p3")
    assert [x.id for x in store.frames(flagged=True)] == [fid]
    assert [x.frame_index for x in store.frames(since_id=fid)] == [4]
    with pytest.raises(StoreError, match="do not pair"):
        store.log_frame("d0", 9, 0.9, "day", None, 0, False, "day", rgb=pair(10, 10)[0],
                        x=pair(12, 10)[1])
    assert store.frame_count() == 2  # the refused frame left no row
    with pytest.raises(StoreError, match="no such frame"):
        store.frame(999)


def test_keep_images_stores_what_log_frame_would_have(store):
    rgb, x = pair(seed=5)
    a = store.log_frame("d0", 5, 0.5, "day", None, 0.0, False, "day")
    store.keep_images(a, rgb, x, {"pooled": np.full(8, 5, np.float32)})
    b = log(store, 5)  # the same frame logged with its images
    fa, fb = store.frame(a), store.frame(b)
    assert (fa.rgb, fa.x, fa.width, fa.height, fa.features) == (fb.rgb, fb.x, fb.width, fb.height, fb.features)
    assert np.array_equal(store.get_image(fa.rgb), rgb)
    c = store.log_frame("d0", 7, 0.7, "day", None, 0.0, False, "day", features={"pooled": np.zeros(8, np.float32)})
    files = lambda: sorted(p.name for p in store.blobs.root.rglob("*") if p.is_file())  # noqa: E731
    blobs = files()
    for bad, match in (((a, rgb, x), "already has its images"), ((999, rgb, x), "no such frame"),
                       ((c, rgb, x), "already has features"),
                       ((store.log_frame("d0", 6, 0.6, "day", None, 0.0, False, "day"), rgb, None), "both images")):
        with pytest.raises(StoreError, match=match):
            store.keep_images(*bad, {"pooled": np.zeros(8, np.float32)})
    assert files() == blobs  # a refused call wrote no blob file


def test_candidate_eviction_keeps_time_spread():
    times = np.array([0.0, 1.0, 1.1, 1.2, 5.0, 9.0])
    assert choose_evict(times) == 2  # 1.1 sits where neighbours are closest
    assert choose_evict(np.array([0.0, 1.0])) == 1


def test_candidate_buffer_capacity_and_span(store):
    cid = store.candidates.open(0.0, info={"scene": "fog?"})
    ids = [log(store, i, flagged=True, images=False) for i in range(40)]
    for i, fid in enumerate(ids):
        store.candidates.add(cid, fid, float(i), np.full(4, i, np.float32))
    assert not store.candidates.add(cid, ids[-1], 39.0)  # already there
    c = store.candidates.get(cid)
    assert (c.count, c.seen, c.capacity, c.t_first, c.t_last) == (5, 40, 5, 0.0, 39.0)
    kept = [it.time for it in store.candidates.frames(cid)]
    assert kept[0] == 0.0 and kept[-1] == 39.0  # span kept
    assert max(np.diff(kept)) <= 2 * 39 / 4  # thinned evenly, not the last five frames
    assert store.candidates.frames(cid)[1].features[0] == kept[1]
    store.candidates.close(cid)
    with pytest.raises(StoreError, match="not open"):
        store.candidates.add(cid, ids[0], 0.0)
    assert store.candidates.list("closed")[0].info == {"scene": "fog?"}


def test_only_an_adapted_candidate_reopens_and_it_remembers_what_it_had_seen(store):
    cid = store.candidates.open(0.0, info={"job": 1})
    fids = [log(store, i, flagged=True, images=False) for i in range(3)]
    store.candidates.add(cid, fids[0], 0.0)
    store.candidates.add(cid, fids[1], 1.0)
    with pytest.raises(StoreError, match="only an adapted one reopens"):
        store.candidates.reopen(cid)  # still open
    store.candidates.close(cid, "adapted", {"job": 1, "set": "new-1"})
    c = store.candidates.reopen(cid, {"refine": "new-1"})
    assert c.status == "open" and c.closed is None
    assert c.info == {"job": 1, "set": "new-1", "refine": "new-1", "seen_at_reopen": 2}
    assert store.candidates.add(cid, fids[2], 2.0) and store.candidates.get(cid).seen == 3
    store.candidates.close(cid, "discarded")
    with pytest.raises(StoreError, match="is discarded"):
        store.candidates.reopen(cid)


def test_job_state_machine(store):
    a = store.jobs.enqueue("adapt", None, {"lr": 0.01})
    b = store.jobs.enqueue("adapt", None, {})
    ja = store.jobs.claim("w1")
    jb = store.jobs.claim("w2")
    assert (ja.id, jb.id, store.jobs.claim("w3")) == (a, b, None)
    with pytest.raises(StoreError, match="held by w1"):
        store.jobs.finish(a, "done", owner="w2")
    store.jobs.heartbeat(a, "w1")
    store.jobs.finish(a, "rejected", {"map50": 0.1}, owner="w1")
    with pytest.raises(StoreError, match="not running"):
        store.jobs.finish(a, "done", owner="w1")
    assert store.jobs.fail(b, "boom", owner="w2", requeue=True) == "pending"
    assert store.jobs.claim("w2").attempts == 2
    store.jobs.fail(b, "boom again", owner="w2")
    assert store.jobs.get(b).status == "failed" and store.jobs.get(b).error == "boom again"
    store.jobs.retry(b)
    assert (store.jobs.get(b).status, store.jobs.get(b).attempts) == ("pending", 0)
    with pytest.raises(StoreError, match="only failed or rejected"):
        store.jobs.retry(b)
    store.jobs.log(a, "gate: map50 0.1 < 0.3")
    assert "gate: map50 0.1 < 0.3" in [line for _, line in store.jobs.logs(a)]
    assert store.jobs.get(a).metrics == {"map50": 0.1}
    # an expired lease is requeued, and failed after max_attempts claims
    c = store.jobs.enqueue("adapt", None, {}, max_attempts=1)
    store.jobs.claim("w9", lease_s=0.01)  # takes b (oldest pending)
    store.jobs.claim("w9", lease_s=0.01)  # takes c
    assert dict(store.jobs.requeue_expired(now=store.jobs.get(c).lease_until + 1)) == {b: "pending",
                                                                             c: "failed"}


def test_bank_registry(store, tmp_path):
    f1 = store.bank.save_file(b"weights-1", "fog")
    e1 = store.bank.register("fog", f1, metrics={"map50": 0.5}, parent="agnostic@1")
    v0 = store.bank.version()
    f2 = store.bank.save_file(b"weights-2", "fog")
    e2 = store.bank.register("fog", f2)
    assert (e1.version, e2.version, store.bank.version()) == (1, 2, v0 + 1)
    assert [e.ref for e in store.bank.active()] == ["fog@2"]  # one active version per name
    assert store.bank.entry("fog", 1).status == "retired"
    assert store.bank.entry("fog").path == f2 and store.bank.verify(e2) == f2
    assert not str(store.bank.list()[0].path).startswith("bank")  # absolute when read back
    with pytest.raises(StoreError, match="does not match expected"):
        store.bank.register("fog", f1, sha256="0" * 64)
    with pytest.raises(StoreError, match="already registered"):
        store.bank.register("fog", f1, version=2)
    with pytest.raises(StoreError, match="missing"):
        store.bank.register("x", tmp_path / "nope.safetensors")
    assert len(store.bank.list()) == 2  # refusals added nothing
    f2.write_bytes(b"weights-X")
    with pytest.raises(StoreError, match="changed since registration"):
        store.bank.verify(store.bank.entry("fog"))
    store.bank.register("new-1", f1, parent="fog@2")
    assert store.bank.rename("fog", "fog2") == 2
    assert store.bank.entry("new-1").parent == "fog2@2"
    store.bank.set_status("fog2", None, "retired")
    assert [e.name for e in store.bank.active()] == ["new-1"]


def test_rename_touches_only_the_exact_parent_name(store, tmp_path):
    f = tmp_path / "w.safetensors"
    f.write_bytes(b"weights")
    for name, parent in (("a_b", None), ("axb", None), ("Fog", None), ("fog", None), ("c1", "axb@1"),
                         ("c2", "fog@1"), ("c3", "a_b@1")):
        store.bank.register(name, f, parent=parent)
    store.bank.rename("a_b", "ab")  # '_' is a LIKE wildcard: 'axb@1' matched it
    store.bank.rename("Fog", "Haze")  # LIKE ignores case: 'fog@1' matched it
    assert {n: store.bank.entry(n).parent for n in ("c1", "c2", "c3")} == {"c1": "axb@1", "c2": "fog@1", "c3": "ab@1"}


def test_annotation_round_trip(store, tmp_path):
    store.meta_set("class_names", ["person", "car"])
    cid = store.candidates.open(0.0)
    ids = [log(store, i, flagged=True, labels={"boxes": [[1, 1, 5, 6]], "labels": [1]})
           for i in range(3)]
    for i, fid in enumerate(ids):
        store.candidates.add(cid, fid, float(i))
    out = store.candidates.export(cid, tmp_path / "exp")
    coco = json.loads((out / "annotations.json").read_text())
    assert [im["id"] for im in coco["images"]] == ids
    assert coco["categories"] == [{"id": 1, "name": "person"}, {"id": 2, "name": "car"}]
    assert coco["annotations"][0]["bbox"] == [1.0, 1.0, 4.0, 5.0]
    name = coco["images"][0]["file_name"]
    assert (out / "rgb" / name).read_bytes() == store.get_blob(store.frame(ids[0]).rgb)
    with pytest.raises(StoreError, match="not an empty directory"):
        store.candidates.export(cid, out)
    # a labeller moves a box and adds one
    coco["annotations"][0]["bbox"] = [2, 2, 4, 4]
    coco["annotations"].append({"id": 9, "image_id": ids[2], "category_id": 1,
                                "bbox": [0, 0, 3, 3]})
    good = tmp_path / "good.json"
    good.write_text(json.dumps(coco))
    bad = json.loads(json.dumps(coco))
    bad["images"][1]["id"] = 12345
    bad_path = tmp_path / "bad.json"
    bad_path.write_text(json.dumps(bad))
    with pytest.raises(StoreError, match="not a frame of candidate"):
        store.candidates.import_labels(cid, bad_path)
    outside = json.loads(json.dumps(coco))
    w = outside["images"][0]["width"]
    outside["annotations"][0]["bbox"] = [w - 2, 1, 5, 5]  # a box past the frame's right edge
    outside_path = tmp_path / "outside.json"
    outside_path.write_text(json.dumps(outside))
    with pytest.raises(StoreError, match="outside its"):
        store.candidates.import_labels(cid, outside_path)
    assert store.stats()["annotated"] == 0  # a mismatched file changed nothing
    assert store.candidates.import_labels(cid, good) == 3
    f0, f2 = store.frame(ids[0]), store.frame(ids[2])
    assert f0.annotations == {"boxes": [[2.0, 2.0, 6.0, 6.0]], "labels": [1]}
    assert f2.boxes_labels("annotations")[1].tolist() == [1, 0]
    assert f0.labels == {"boxes": [[1, 1, 5, 6]], "labels": [1]}  # stream ground truth kept


def test_forward_migration_keeps_data(tmp_path):
    root = tmp_path / "old"
    root.mkdir()
    db = Database(sqlite3.connect(root / "store.db", isolation_level=None))
    migrate(db, target=1)
    db.execute("INSERT INTO frames(drive, frame_index, flagged, created) VALUES ('d', 7, 0, 0)")
    db.conn.close()
    with pytest.raises(StoreError, match="older"):
        Store.open(root, readonly=True)
    with Store.open(root) as s:
        assert s.frame(1).frame_index == 7 and s.frame(1).annotations is None
        assert s.db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] \
            == str(SCHEMA_VERSION)


def test_config_saved_and_readonly(tmp_path):
    root = tmp_path / "a"
    Store.open(root, config=StoreConfig(reservoir_capacity=7, seed=3)).close()
    with Store.open(root, config=StoreConfig(reservoir_capacity=99)) as s:
        assert (s.config.reservoir_capacity, s.config.seed) == (7, 3)  # saved config wins
    with Store.open(root, readonly=True) as r:
        with pytest.raises(StoreError, match="read-only"):
            r.jobs.enqueue("adapt")
    with pytest.raises(StoreError, match="not a store"):
        Store.open(tmp_path / "nothing", create=False)
    assert not (tmp_path / "nothing").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(StoreError, match="not empty"):
        Store.open(tmp_path / "full")


def test_cli_tables_and_json(store):
    runner = CliRunner()
    fid = log(store, 1)
    store.reservoir.offer("day", fid, np.ones(4))
    j = store.jobs.enqueue("adapt", None, {})
    store.jobs.claim("w")
    store.jobs.fail(j, "oom", owner="w")
    store.bank.register("fog", store.bank.save_file(b"w", "fog"), metrics={"map50": 0.4})
    root = str(store.root)
    r = runner.invoke(app, ["memory", "stats", root, "--json"])
    st = json.loads(r.stdout)
    assert r.exit_code == 0 and st["frames"] == 1 and st["reservoir"]["day"]["items"] == 1
    assert st["blob_bytes"] > 0 and st["jobs"]["failed"] == 1
    r = runner.invoke(app, ["memory", "stats", root, "--check"])
    assert r.exit_code == 0 and "reservoir day" in r.stdout and "integrity" in r.stdout
    r = runner.invoke(app, ["bank", "list", root, "--json"])
    assert [s["name"] for s in json.loads(r.stdout)["sets"]] == ["fog"]
    assert "fog" in runner.invoke(app, ["bank", "list", root]).stdout
    r = runner.invoke(app, ["bank", "show", root, "fog", "--verify", "--json"])
    assert json.loads(r.stdout)["verified"] is True
    r = runner.invoke(app, ["jobs", "show", root, str(j), "--json"])
    assert json.loads(r.stdout)["error"] == "oom"
    assert "oom" in runner.invoke(app, ["jobs", "list", root]).stdout
    assert runner.invoke(app, ["jobs", "retry", root, str(j)]).exit_code == 0
    assert store.jobs.get(j).status == "pending"
    assert runner.invoke(app, ["bank", "rename", root, "fog", "fog-a"]).exit_code == 0
    assert runner.invoke(app, ["bank", "retire", root, "fog-a"]).exit_code == 0
    assert store.bank.active() == []


def test_background_logger_commits_in_order_and_reports_errors(store):
    cid = store.candidates.open(0.0)
    with store.background_logger(max_pending=4) as lg:
        futs = []
        for i in range(6):
            rgb, x = pair(seed=i)
            futs.append(lg.submit("d0", i, float(i), "day", None, 0.0, i >= 3, "day", rgb=rgb,
                                  x=x, features={"pooled": np.full(4, i, np.float32)},
                                  reservoir=None if i >= 3 else ("day", np.ones(2)),
                                  candidate=(cid, float(i), None) if i >= 3 else None))
            rgb[:] = 0  # the caller reuses its buffer: the logger copied it
        lg.flush()
        ids = [f.result() for f in futs]
    assert [store.frame(i).frame_index for i in ids] == list(range(6))
    assert np.array_equal(store.get_image(store.frame(ids[5]).rgb), pair(seed=5)[0])
    assert store.reservoir.counts()["day"]["seen"] == 3 and store.candidates.get(cid).count == 3
    lg = store.background_logger()
    bad = lg.submit("d0", 9, 9.0, "day", None, 0.0, False, "day", rgb=pair(8, 8)[0],
                    x=pair(9, 8)[1])
    with pytest.raises(StoreError, match="do not pair"):
        bad.result(timeout=10)
    with pytest.raises(StoreError, match="do not pair"):
        lg.submit("d0", 10, 10.0, "day", None, 0.0, False, "day")
    with pytest.raises(StoreError):
        lg.close()
    assert store.frame_count() == 6


def test_bank_version_seen_by_another_connection(store):
    other = Store.open(store.root, readonly=True)
    try:
        v = other.bank.version()
        store.bank.register("fog", store.bank.save_file(b"w", "fog"))
        assert other.bank.version() == v + 1  # the agent's poll sees the worker's commit
        assert [e.name for e in other.bank.active()] == ["fog"]
    finally:
        other.close()
    with pytest.raises(StoreError, match="expected one of"):
        store.jobs.list("bogus")


def test_bench_command_reports_its_figures():
    r = CliRunner().invoke(app, ["memory", "bench", "--frames", "6", "--size", "32",
                                 "--paced", "3", "--frame-ms", "5", "--json"])
    assert r.exit_code == 0, r.output
    b = json.loads(r.stdout.strip().splitlines()[-1])
    assert b["frames"] == 6 and b["blob_bytes_per_frame"] > 32 * 32  # 2 PNGs + features
    assert b["ratio_to_inference"] == pytest.approx(b["ms_per_frame"] / 5, rel=1e-3, abs=1e-3)
    assert b["frame_ms_assumed"] is False and b["background_paced_frames"] == 3


def test_prune_keeps_what_replay_and_candidates_need_and_frees_the_rest(store):
    import os
    import time

    ids = [log(store, i) for i in range(30)]
    dup = store.log_frame("d0", 99, 9.9, "day", None, 0.0, False, "day", rgb=pair(seed=3)[0])  # shares frame 3's rgb
    for fid in ids[:10]:
        store.reservoir.offer("day", fid, np.zeros(4, np.float32))
    kept_res = {it.frame_id for it in store.reservoir.items()}
    cid = store.candidates.open(0.0)
    store.candidates.add(cid, ids[12], 1.2, np.zeros(4, np.float32))
    orphan_old = store.blobs.root / "ab" / ("ab" * 32 + ".png")
    orphan_old.parent.mkdir(parents=True, exist_ok=True)
    orphan_old.write_bytes(b"left by a crash")
    os.utime(orphan_old, (time.time() - 7200, time.time() - 7200))
    orphan_new = store.blobs.root / "ab" / ("cd" * 32 + ".png")
    orphan_new.write_bytes(b"in flight: renamed, row not yet committed")
    before = store.stats()

    dry = store.prune(keep_last=5, dry_run=True)
    assert store.stats() == before and orphan_old.exists()
    r = store.prune(keep_last=5)
    assert {k: r[k] for k in ("frames_dropped", "blobs_dropped", "unnamed_files")} == \
        {k: dry[k] for k in ("frames_dropped", "blobs_dropped", "unnamed_files")}
    left = {f.id for f in store.frames()}
    newest5 = set((ids + [dup])[-5:])
    assert left == newest5 | kept_res | {ids[12]}
    assert r["frames_dropped"] == 31 - len(left) and r["bytes_freed"] > 0
    assert not orphan_old.exists() and orphan_new.exists()
    assert store.verify_blobs() == [] and store.integrity_check() == "ok"
    assert store.get_image(store.frames([dup])[0].rgb).shape == (24, 32, 3)  # shared blob kept
    n_files = sum(1 for p in store.blobs.root.rglob("*") if p.is_file() and p.parent.name != "tmp")
    assert n_files == store.stats()["blobs"] + 1  # every file is named, but the one in flight
    again = store.prune(keep_last=5)
    assert again["frames_dropped"] == again["blobs_dropped"] == 0
    assert store.prune(keep_last=1, older_than_s=3600)["frames_dropped"] == 0  # not old enough
    assert store.frames()[-1].id == dup  # the newest frame always stays


@pytest.mark.parametrize("args", [["--keep-last", "0"], ["--keep-last", "-3"], ["--older-than-days", "-1"]])
def test_prune_bad_policy_is_one_line_and_changes_nothing(store, args, capsys):
    from adapt.cli import main

    for i in range(4):
        log(store, i)
    before = store.stats()
    with pytest.raises(SystemExit) as e:
        main(["memory", "prune", str(store.root), *args])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rgbx: error:"), err
    assert store.stats() == before


def test_prune_cli_json(store):
    for i in range(6):
        log(store, i)
    r = CliRunner().invoke(app, ["memory", "prune", str(store.root), "--keep-last", "2", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["frames_dropped"] == 4


def test_prune_counts_an_old_dropped_blob_once(store):
    import os
    import time

    for i in range(4):
        log(store, i)
    old = time.time() - 7200
    for p in store.blobs.root.rglob("*"):
        if p.is_file():
            os.utime(p, (old, old))
    r = store.prune(keep_last=1, dry_run=True)
    assert r["frames_dropped"] == 3 and r["blobs_dropped"] == 9 and r["unnamed_files"] == 0
    r = store.prune(keep_last=1)
    assert r["frames_dropped"] == 3 and r["blobs_dropped"] == 9 and r["unnamed_files"] == 0
    assert store.verify_blobs() == []


def test_a_store_on_read_only_media_reads(tmp_path):
    """A cleanly closed store (no -wal or -shm beside it) on a read-only file system: stats,
    bank list and prune --dry-run work. Needs a tmpfs mount; skipped where that is not allowed."""
    import shutil
    import subprocess

    from adapt.cli import main

    mnt = tmp_path / "media"
    mnt.mkdir()
    if shutil.which("mount") is None or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mnt)],
                                                       capture_output=True).returncode != 0:
        pytest.skip("no permission to mount a tmpfs here")
    try:
        with Store.open(mnt / "agent") as s:
            log(s, 0)
        assert sorted(p.name for p in (mnt / "agent").iterdir() if p.name.startswith("store.db")) == ["store.db"]
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        with Store.open(mnt / "agent", create=False, readonly=True) as s:
            assert s.stats()["frames"] == 1
        for argv in (["memory", "stats", str(mnt / "agent")], ["bank", "list", str(mnt / "agent")],
                     ["memory", "prune", str(mnt / "agent"), "--dry-run", "--keep-last", "1"]):
            main(argv)  # returns: no error
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)  # lazy: never left mounted under tmp


def test_the_frames_log_json_is_the_standard_encoders_text():
    """frames.dumps (orjson) writes what json.dumps(to_jsonable(...)) wrote, NaN and inf included."""
    import json

    from memory.frames import dumps, to_jsonable

    rng = np.random.default_rng(0)
    cases = [{"boxes": rng.uniform(0, 300, (100, 4)).astype(np.float32), "scores": rng.uniform(size=100),
              "classes": rng.integers(0, 3, 100)},
             {"day": 0.12345, "night": np.float32(0.5)}, {"boxes": np.zeros((0, 4)), "labels": np.zeros(0, np.int64)},
             {"t": np.arange(6).reshape(2, 3).T, "b": np.array([True, False]), "s": np.array(["a"])},
             {1: [np.int64(3), np.float16(0.5), None]}, {"nan": float("nan"), "inf": np.array([np.inf])},
             {"zero_d": np.array(3), "flag": np.array(True)}, {"text": "caf\u00e9 \u2028 a\x7fb"}]
    for c in cases:
        assert dumps(c) == json.dumps(to_jsonable(c), separators=(",", ":"))
    assert dumps(None) is None
    with pytest.raises(TypeError):  # what json.dumps refused, dumps refuses too
        dumps({"when": __import__("datetime").date(2026, 1, 1)})


def test_encode_npy_writes_np_saves_bytes():
    """encode_npy's cached header + raw data is byte for byte what np.save writes, on the first
    call for a dtype and shape and on later ones (0-d, non-contiguous, big-endian, structured)."""
    import io

    from memory import blobs
    from memory.blobs import decode_npy, encode_npy

    def reference(a, half=False):
        a = np.asarray(a)
        if half and np.issubdtype(a.dtype, np.floating):
            a = a.astype(np.float16)
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
        return buf.getvalue()

    rng = np.random.default_rng(0)
    base = rng.standard_normal((6, 5, 4))
    cases = [base.astype(np.float32)[0, 0], base.astype(np.float32), base.astype(np.float64)[::2, :, 1:],
             base.T, np.asfortranarray(base), np.float32(2.5), np.array(7, np.int64), np.zeros((0, 4)),
             np.arange(12, dtype=np.uint8).reshape(3, 4), np.array([True, False]),
             base[0].astype(np.complex64), base[0].astype(">f4"), base[0].astype(np.int16)[:, ::-1],
             np.zeros(3, dtype=[("a", "<f4"), ("b", "<i2")]), np.array(["2026-01-01", "2026-01-03"], dtype="datetime64[D]"),
             rng.standard_normal((1, 100000)).astype(np.float32)]
    blobs._NPY_HEADERS.clear()
    for _ in range(2):  # the first pass fills the header cache, the second reads it
        for c in cases:
            for half in (False, True):
                got = encode_npy(c, half)
                assert got == reference(c, half), (np.asarray(c).dtype, np.shape(c), half)
                back = decode_npy(got)
                assert back.shape == (np.shape(c) or (1,)) and back.tobytes() == np.asarray(c).astype(back.dtype).tobytes()
    assert ("<f4", (4,)) in blobs._NPY_HEADERS and not any(k[0].startswith("|V") for k in blobs._NPY_HEADERS)
    with pytest.raises(StoreError):
        encode_npy(np.array([{}], dtype=object))
