"""The driving agent: hysteresis at stream level, routing while unknown, buffering, job enqueue,
inline adaptation and hot reload of sets written by another process."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import adapt.job.run
from adapt.agent.runtime import JOB_KIND, Agent
from adapt.bank_files import SET_KIND
from conftest import DRIVE_SEGMENTS, SIZE, agent_config
from memory.store import Store
from scenarios.world import render_sample

REPO = Path(__file__).resolve().parents[1]
FOG = range(DRIVE_SEGMENTS[0][1], DRIVE_SEGMENTS[0][1] + DRIVE_SEGMENTS[1][1])  # frame indices 30..69


def test_one_long_unknown_segment_opens_one_candidate_and_one_job(queued_agent):
    res, summary = queued_agent.results, queued_agent.summary
    assert summary["frames"] == len(res) == sum(n for _, n in DRIVE_SEGMENTS)
    events = [(r.index, r.event) for r in res if r.event]
    enters = [i for i, e in events if e == "enter"]
    exits = [i for i, e in events if e == "exit"]
    assert len(enters) == 1 and enters[0] in FOG, events
    assert len(exits) == 1 and exits[0] > FOG[-1], events  # left after the fog ended (m frames under)
    assert all(r.state == "known" for r in res[:FOG[0]])  # the first day segment never flags
    # while unknown the unknown-scene set (default x-adapter, the thermal path) detects, whatever
    # the classifier says
    assert all(r.set_name == "x-adapter" for r in res if r.state == "unknown")
    assert summary["flagged"] == sum(r.state == "unknown" for r in res) >= 30
    assert len(summary["candidates"]) == 1 and summary["candidates"][0]["status"] == "queued"
    assert [j["status"] for j in summary["jobs"]] == ["pending"]
    assert summary["bank"] == ["agnostic", "x-adapter", "day", "night"]  # worker mode: nothing trained here
    with Store.open(queued_agent.dir, create=False) as st:
        cand = st.candidates.list()[0]
        job = st.jobs.list()[0]
        assert job.kind == JOB_KIND and job.candidate_id == cand.id
        assert job.params["job"]["epochs"] == 1 and job.params["fallback"] == "agnostic"
        assert cand.count >= 30 and cand.span >= 1.0
        frames = st.frames([it.frame_id for it in st.candidates.frames(cand.id, with_features=False)])
        assert {f.true_scene for f in frames} == {"fog"}  # buffered from the onset, inside the fog
        # buffered frames keep their images, the onset's too (they waited in memory until the enter)
        assert all(f.rgb and f.x and "pooled" in f.features for f in frames)
        assert st.frame_count() == len(res)
        assert st.bank.active() == []
        assert st.meta_get("agent_config")["trigger_frames"] == 30  # saved for a restarted agent


def test_isolated_odd_frames_open_no_candidate(agent_world, drive_frames, tmp_path):
    ag = Agent(agent_world.models, tmp_path / "agent", agent_config(), adapt="inline", device="cpu")
    # single fog stills (and one pair) spliced into a day drive, away from its frames 16-19: there
    # a pedestrian filling much of the 64 px frame lifts the image statistics over the threshold
    # for four frames on its own (under k=5, so the drive alone opens nothing)
    odd = {3, 4, 10, 27}
    over = []
    try:
        for k, s in enumerate(drive_frames[:30]):
            if k in odd:
                f = render_sample("fog", 100 + k, size=SIZE, classes=agent_world.class_names)
                f.drive, f.frame_index, f.time = s.drive, s.frame_index, s.time
                s = f
            r = ag.step(s)
            assert r.state == "known" and r.event is None and r.candidate is None, (k, r)
            over.append(r.novelty > ag.monitor.threshold_)
        assert odd <= {k for k, o in enumerate(over) if o}  # each odd frame was over threshold on its own
        assert ag.store.candidates.list() == [] and ag.store.jobs.list() == []
        assert ag.store.frame_count() == 30
        assert not any(f.rgb or f.x or f.features for f in ag.store.frames())  # no stretch turned unknown
    finally:
        ag.close()


def test_adapt_off_buffers_but_queues_nothing(agent_world, drive_frames, tmp_path):
    ag = Agent(agent_world.models, tmp_path / "agent", agent_config(), adapt="off", device="cpu")
    try:
        for s in drive_frames[25:70]:
            ag.step(s)
        (cand,) = ag.store.candidates.list()
        assert cand.status == "closed" and cand.info.get("awaiting") == "adapt off" and cand.count >= 30
        assert ag.store.jobs.list() == []
        assert ag._checkpoints._thread.is_alive()  # the drive loop's commits leave checkpoints to it
    finally:
        ag.close()
    assert not ag._checkpoints._thread.is_alive()


def test_an_agent_that_fails_to_start_closes_its_store_and_checkpoint_thread(agent_world, tmp_path, monkeypatch):
    import threading

    def boom(self):
        raise RuntimeError("injected")
    monkeypatch.setattr(Agent, "_new_stream", boom)
    before = set(threading.enumerate())  # other tests' agents may still hold theirs
    with pytest.raises(RuntimeError, match="injected"):
        Agent(agent_world.models, tmp_path / "agent", agent_config(), adapt="off", device="cpu")
    assert not [t for t in set(threading.enumerate()) - before if t.name == "rgbx-store-checkpoint"]


def test_labels_none_closes_the_candidate_awaiting_labels(agent_world, drive_frames, tmp_path):
    ag = Agent(agent_world.models, tmp_path / "agent", agent_config(labels="none"), adapt="inline", device="cpu")
    try:
        for s in drive_frames[25:70]:
            ag.step(s)
        (cand,) = ag.store.candidates.list()
        assert cand.status == "closed" and cand.info == {"awaiting": "labels"}
        assert ag.store.jobs.list() == [] and ag.store.bank.active() == []
        assert list(ag.model.sets) == ["agnostic", "x-adapter", "day", "night"]
    finally:
        ag.close()


def test_inline_crash_leaves_the_running_model_and_bank_alone(agent_world, agent_copy, drive_frames):
    def boom(step):
        if step == "register":
            raise RuntimeError("injected before register")

    with Agent(agent_world.models, agent_copy, None, adapt="inline", device="cpu", before_step=boom) as ag:
        (job,) = ag.store.jobs.list()
        ag.run_job_inline(job.id)
        job = ag.store.jobs.get(job.id)
        assert job.status == "failed" and "injected before register" in job.error
        assert ag.store.bank.active() == [] and ag.store.bank.version() == 0
        assert list(ag.model.sets) == ["agnostic", "x-adapter", "day", "night"]
        assert list(ag.model.scenes) == ["day", "night"]  # the job grew a copy, not the driving model
        r = ag.step(drive_frames[0])  # and the agent drives on
        assert r.set_name in ag.model.sets
    with pytest.raises(Exception, match="closed"):  # closed on leaving the block
        ag.store.jobs.list()


# Another process registers a bank entry the way a job's last step does: the files are copied
# into the bank folder and ONE registry row names the set file, the grown classifier and the
# monitor (with hashes). The script imports only the store (no torch), so the test stays fast.
REGISTER = """
import hashlib, shutil, sys
from pathlib import Path
from memory.store import Store


def register(agent, src, name):
    sha = lambda p: hashlib.sha256(p.read_bytes()).hexdigest()
    with Store.open(agent, create=False) as st:
        dest = st.bank.dir / f"{name}-ext"
        dest.mkdir(parents=True)
        for f in Path(src).iterdir():
            shutil.copyfile(f, dest / f.name)
        rel = lambda p: str(p.relative_to(st.root))
        st.bank.register(name, dest / "set.safetensors", kind="fusion", scene=name, parent="day", metrics={
            "classifier_file": rel(dest / "classifier.safetensors"), "classifier_sha256": sha(dest / "classifier.safetensors"),
            "monitor_file": rel(dest / "monitor.json"), "monitor_sha256": sha(dest / "monitor.json")})
        return dest


if __name__ == "__main__":
    register(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3])
"""


def register_here(agent, src, name):
    """The same registration, in this process."""
    ns = {"__name__": "register_here"}
    exec(REGISTER, ns)
    return ns["register"](agent, src, name)


def _entry_files(agent_world, ag, out: Path, scene: str = "fog") -> Path:
    """A set file, a classifier grown by ``scene`` and a monitor that counts it as known."""
    import copy
    import shutil

    from adapt.bank_files import save_classifier
    from adapt.novelty.monitor import NoveltyMonitor

    out.mkdir()
    for ext in ("safetensors", "json"):  # a set file and its sidecar
        shutil.copyfile(agent_world.models / "sets" / f"day.{ext}", out / f"set.{ext}")
    clf = copy.deepcopy(ag.model.classifier)
    clf.grow(scene)
    save_classifier(clf, out / "classifier.safetensors")
    mon = NoveltyMonitor.load(agent_world.models, "monitor")
    mon.info["scenes"] = ["day", "night", scene]
    mon.save(out, "monitor")
    return out


def test_hot_reload_of_a_set_registered_by_another_process(agent_world, drive_frames, tmp_path):
    ag = Agent(agent_world.models, tmp_path / "agent", agent_config(), adapt="worker", device="cpu")
    try:
        before = ag.monitor
        ag.step(drive_frames[0])
        src = _entry_files(agent_world, ag, tmp_path / "entry")
        assert "fog" not in ag.model.sets
        p = subprocess.run([sys.executable, "-c", REGISTER, str(tmp_path / "agent"), str(src), "fog"], cwd=REPO,
                           env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        r = ag.step(drive_frames[1])  # the next frame: the bank is reloaded before it is processed
        assert "fog" in ag.model.sets and ag.model.scenes == ["day", "night", "fog"]
        assert ag.monitor is not before and ag.monitor.info["scenes"] == ["day", "night", "fog"]
        assert sorted(ag.store.frame(r.frame_id).probs) == ["day", "fog", "night"]  # the grown classifier ran
        (entry,) = ag.store.bank.active(SET_KIND)
        assert ag.bank.state.sets == {"fog": entry.ref} and ag.bank.state.classifier_ref == entry.ref
        # a retire in the store is picked up the same way: the set leaves the running model
        ag.store.bank.set_status("fog", None, "retired")
        ag.step(drive_frames[2])
        assert "fog" not in ag.model.sets and ag.model.scenes == ["day", "night"]
        assert ag.monitor is before
    finally:
        ag.close()


def test_inline_job_adapts_and_reloads(agent_world, drive_frames, tmp_path):
    ag = Agent(agent_world.models, tmp_path / "agent", agent_config(), adapt="inline", device="cpu")
    try:
        jobs = []
        for s in drive_frames[25:75]:
            r = ag.step(s)
            jobs += r.jobs
        (jid,) = jobs
        job = ag.store.jobs.get(jid)
        assert job.status == "done", job.error
        assert job.metrics["bank_entry"] == "new-1@1" and job.metrics["gate"]["accepted"]
        assert set(job.metrics["seconds"]) == set(adapt.job.run.STEPS)
        assert "new-1" in ag.model.sets and "new-1" in ag.model.scenes
        probs = np.asarray(list(ag.store.frame(r.frame_id).probs.values()))
        assert len(probs) == 3 and abs(probs.sum() - 1) < 5e-3  # stored rounded
    finally:
        ag.close()


def test_bad_adapt_mode(agent_world, tmp_path):
    with pytest.raises(ValueError, match="unknown adapt mode"):
        Agent(agent_world.models, tmp_path / "agent", adapt="sometimes")
    assert not (tmp_path / "agent").exists()


def test_a_buffer_of_two_new_conditions_is_split_into_two_jobs(agent_world, tmp_path):
    from adapt.agent.sources import spec_source
    from scenarios.drive import drive_from_segments

    cfg = agent_config()
    cfg.trigger_frames = 55  # the buffer fills while it holds both fog and snow
    spec = drive_from_segments("two", [("day", 10), ("fog", 30), ("snow", 30), ("day", 10)], seed=1, size=SIZE)
    ag = Agent(agent_world.models, tmp_path / "agent", cfg, adapt="worker", device="cpu")
    try:
        summary = ag.run(spec_source(spec))
        parent, *children = ag.store.candidates.list()
        assert parent.status == "closed" and parent.info["split"] == 2, parent
        assert [c.status for c in children] == ["queued", "queued"]
        assert [c.info["parent"] for c in children] == [parent.id, parent.id]
        assert sum(c.count for c in children) == parent.count
        jobs = ag.store.jobs.list()
        assert sorted(j.candidate_id for j in jobs) == [c.id for c in children]
        assert [j["status"] for j in summary["jobs"]] == ["pending", "pending"]
        for c, scene in zip(children, ("fog", "snow")):  # numbered by first appearance
            frames = ag.store.frames([it.frame_id for it in ag.store.candidates.frames(c.id, with_features=False)])
            assert sum(f.true_scene == scene for f in frames) >= 0.9 * len(frames), (scene, [f.true_scene for f in frames])
    finally:
        ag.close()


@pytest.mark.parametrize("fog_frames, status", [(25, "queued"), (8, "discarded")])
def test_a_stream_that_ends_while_unknown_judges_its_candidate(agent_world, drive_frames, tmp_path, fog_frames, status):
    from adapt.agent.sources import Source

    frames = drive_frames[25:30 + fog_frames]  # 5 day frames, then fog to the end of the stream
    ag = Agent(agent_world.models, tmp_path / "agent", agent_config(), adapt="worker", device="cpu")
    try:
        ag.run(Source("d", len(frames), iter(frames), agent_world.class_names))
        (cand,) = ag.store.candidates.list()
        assert cand.status == status
        assert len(ag.store.jobs.list()) == (status == "queued")
        assert ag.candidate is None
    finally:
        ag.close()


def test_a_corrupt_bank_entry_does_not_stop_the_drive(agent_world, drive_frames, tmp_path):
    lines: list[str] = []
    ag = Agent(agent_world.models, tmp_path / "agent", agent_config(), adapt="worker", device="cpu", log=lines.append)
    try:
        dest = register_here(tmp_path / "agent", _entry_files(agent_world, ag, tmp_path / "bad"), "fog")
        with open(dest / "classifier.safetensors", "ab") as f:
            f.write(b"garbage")
        for s in drive_frames[:3]:
            r = ag.step(s)
            assert r.set_name in ("agnostic", "day", "night")
        assert [ln for ln in lines if "not loaded" in ln and "classifier" in ln and "sha256" in ln] == lines[:1]
        assert len(lines) == 1  # tried once per bank version, not once per frame
        assert ag.model.scenes == ["day", "night"] and ag.store.frame_count() == 3
        ag.store.bank.set_status("fog", None, "retired")  # a new bank version: tried again
        register_here(tmp_path / "agent", _entry_files(agent_world, ag, tmp_path / "good", "snow"), "snow")
        ag.step(drive_frames[3])
        assert "snow" in ag.model.sets and ag.model.scenes == ["day", "night", "snow"]
        assert "fog" not in ag.model.sets
    finally:
        ag.close()


def test_a_reload_mid_candidate_queues_it_instead_of_orphaning_it(agent_world, drive_frames, tmp_path):
    ag = Agent(agent_world.models, tmp_path / "agent", agent_config(), adapt="worker", device="cpu")
    try:
        for s in drive_frames[25:52]:  # into the fog: a candidate opens, short of the trigger
            ag.step(s)
        (cand,) = ag.store.candidates.list()
        assert cand.status == "open" and 10 <= cand.count < 30
        register_here(tmp_path / "agent", _entry_files(agent_world, ag, tmp_path / "entry", "snow"), "snow")
        ag.step(drive_frames[52])  # reload: the monitor changed under the open candidate
        assert ag.store.candidates.get(cand.id).status == "queued" and len(ag.store.jobs.list()) == 1
        assert ag.candidate is None
        assert [c.status for c in ag.store.candidates.list()] == ["queued"]
    finally:
        ag.close()


def test_the_fallback_set_routes_unknown_and_unsure_frames(agent_world, drive_frames, tmp_path):
    from adapt.config import AgentConfig
    from detector.errors import ModelError

    with pytest.raises(ModelError, match="fallback set 'nope'"):
        Agent(agent_world.models, tmp_path / "bad", AgentConfig(fallback="nope"), device="cpu")
    assert not (tmp_path / "bad").exists()
    cfg = agent_config()
    cfg.fallback = "x-adapter"
    ag = Agent(agent_world.models, tmp_path / "agent", cfg, device="cpu")
    try:
        # the untrained classifier is never 0.8 sure: every frame, known or not, takes the fallback
        assert {ag.step(s).set_name for s in drive_frames[28:40]} == {"x-adapter"}
    finally:
        ag.close()


def test_a_renamed_set_is_still_routed_to(agent_world, agent_copy, drive_frames):
    from adapt.agent.worker import work

    assert work(agent_copy, once=True, device="cpu") == [{"id": 1, "status": "done"}]
    with Store.open(agent_copy, create=False) as st:
        st.bank.rename("new-1", "fog")
    cfg = agent_config()
    cfg.min_confidence = 0.0  # route every known frame to the classifier's pick
    ag = Agent(agent_world.models, agent_copy, cfg, adapt="worker", device="cpu")
    try:
        assert "fog" in ag.model.sets and "new-1" not in ag.model.sets
        assert ag.model.scenes == ["day", "night", "fog"]  # the classifier's scene follows the rename
        routed = {(r.scene, r.set_name) for r in map(ag.step, drive_frames[:12]) if r.state == "known"}
        assert routed and all(scene == set_name for scene, set_name in routed)
    finally:
        ag.close()


def test_unknown_frames_take_the_unknown_set_and_unsure_known_frames_the_fallback(agent_world, drive_frames,
                                                                                   tmp_path):
    from adapt.config import AgentConfig
    from detector.errors import ModelError

    with pytest.raises(ModelError, match="unknown-scene set 'nope'"):
        Agent(agent_world.models, tmp_path / "bad", AgentConfig(unknown_set="nope"), device="cpu")
    assert not (tmp_path / "bad").exists()
    cfg = agent_config()
    cfg.unknown_set = "x-adapter"
    ag = Agent(agent_world.models, tmp_path / "agent", cfg, adapt="off", device="cpu")
    try:
        res = [ag.step(s) for s in drive_frames[20:50]]  # day, then the fog from frame 30
    finally:
        ag.close()
    assert {r.set_name for r in res if r.state == "unknown"} == {"x-adapter"}
    assert {r.set_name for r in res if r.state == "known"} == {"agnostic"}  # the classifier is never sure
    assert any(r.state == "unknown" for r in res) and any(r.state == "known" for r in res)


def _adapted_in_fog_then_flagged(ag: Agent, drive_frames, monkeypatch):
    """Drive ``ag`` into the fog until its first inline job made new-1; returns the rest of the fog
    as an iterator, every frame of it forced unknown from now on."""
    from adapt.novelty.monitor import NoveltyMonitor

    fog = iter(drive_frames[25:FOG[-1] + 1])
    for s in fog:
        if ag.step(s).jobs:
            break
    assert [j.status for j in ag.store.jobs.list()] == ["done"] and "new-1" in ag.model.scenes
    real = NoveltyMonitor.score
    monkeypatch.setattr(NoveltyMonitor, "score", lambda self, **kw: real(self, **kw) + 1e9)
    return fog


def test_unknown_frames_of_an_adapted_scene_refine_it_instead_of_opening_a_candidate(agent_world, drive_frames,
                                                                                     tmp_path, monkeypatch):
    """After the first job made new-1 mid-fog, the rest of the fog is flagged again (forced here):
    the classifier calls it new-1, so new-1's candidate reopens and its refinement trains new-1@2."""
    cfg = agent_config()
    cfg.trigger_frames, cfg.min_frames = 12, 8
    ag = Agent(agent_world.models, tmp_path / "agent", cfg, adapt="inline", device="cpu")
    try:
        fog = _adapted_in_fog_then_flagged(ag, drive_frames, monkeypatch)
        rest = [ag.step(s) for s in fog]
        assert sum(r.scene == "new-1" for r in rest[:4]) >= 3, [r.scene for r in rest]
        (cand,) = ag.store.candidates.list()  # reopened, not a second one
        jobs = ag.store.jobs.list()
        assert [j.status for j in jobs] == ["done", "done"], [j.error for j in jobs]
        assert jobs[1].params["refine"] == "new-1" and jobs[1].candidate_id == cand.id
        assert [e.ref for e in ag.store.bank.active()] == ["new-1@2"]
        assert list(ag.model.scenes) == ["day", "night", "new-1"] and cand.status == "adapted"
        frames = ag.store.frames([it.frame_id for it in ag.store.candidates.frames(cand.id, with_features=False)])
        assert all(f.rgb and f.x and "pooled" in f.features for f in frames)  # the reopened stretch's onset too
    finally:
        ag.close()


def test_a_reopened_stretch_too_short_to_refine_goes_back_to_backing_its_scene(agent_world, drive_frames,
                                                                              tmp_path, monkeypatch):
    """A refinement needs min_frames new frames: when the stream ends sooner, new-1 stays as it
    is and its candidate backs it again, the reopening marks dropped and the new frames kept for
    the next refinement (the same way back as a done or rejected refinement)."""
    from adapt.job.run import REOPEN_KEYS

    cfg = agent_config()
    cfg.trigger_frames, cfg.min_frames = 12, 8
    lines: list[str] = []
    ag = Agent(agent_world.models, tmp_path / "agent", cfg, adapt="inline", device="cpu", log=lines.append)
    try:
        fog = _adapted_in_fog_then_flagged(ag, drive_frames, monkeypatch)
        (cand,) = ag.store.candidates.list()
        sets_before = [e.ref for e in ag.store.bank.active()]
        for s in fog:
            ag.step(s)
            if ag.store.candidates.get(cand.id).info.get("refine"):
                break
        else:
            pytest.fail("the flagged stretch never reopened new-1's candidate")
        reopened = ag.store.candidates.get(cand.id)
        assert reopened.seen - cand.seen < cfg.min_frames, "the stretch is already long enough to refine"
        assert ag.end_stream() == []
        back = ag.store.candidates.get(cand.id)
        assert back.status == "adapted" and not set(REOPEN_KEYS) & set(back.info), back.info
        assert back.seen == reopened.seen > cand.seen  # the new frames stay in the buffer
        assert [j.status for j in ag.store.jobs.list()] == ["done"]  # no refinement job
        assert [e.ref for e in ag.store.bank.active()] == sets_before
        assert any(f"candidate {cand.id} back to adapted" in line for line in lines), lines
    finally:
        ag.close()


def test_prepare_frame_is_prepare_samples_of_one_frame():
    """The agent's one-frame preparation gives prepare_samples' arrays and scale, and refuses
    what it refuses with the same error, for frames at the model's size and others."""
    from detector.data import prepare_frame, prepare_samples
    from detector.errors import ModelError
    from scenarios.sample import Sample

    rng = np.random.default_rng(0)
    names = ["car", "person", "bike"]

    def sample(h, w, labels=(0, 2), boxes=None, **kw):
        rgb, x = rng.integers(0, 256, (h, w, 3), np.uint8), rng.integers(0, 256, (h, w), np.uint8)
        boxes = np.tile([1.0, 2.0, 5.0, 6.0], (len(labels), 1)) if boxes is None else boxes
        return Sample("s", kw.pop("rgb", rgb), kw.pop("x", x), np.asarray(boxes, np.float32),
                      np.asarray(labels, np.int64), **kw)

    at_size = sample(SIZE, SIZE)
    cases = [at_size, sample(SIZE, SIZE, labels=()), sample(SIZE // 2, SIZE), sample(SIZE + 9, SIZE - 3),
             sample(SIZE, SIZE, rgb=np.asfortranarray(at_size.rgb)), sample(SIZE, SIZE, x=at_size.x.astype(np.int16))]
    for s in cases:
        ps = prepare_samples([s], 1, SIZE, names)
        rgb, x, scale = prepare_frame(s, SIZE, names)
        assert rgb.dtype == x.dtype == np.uint8 and rgb.shape == ps.rgb.shape and x.shape == ps.x.shape
        assert np.array_equal(rgb, ps.rgb) and np.array_equal(x, ps.x) and scale == float(ps.scale[0])
    assert np.shares_memory(prepare_frame(at_size, SIZE, names)[0], at_size.rgb)  # no copy at the model's size
    for bad, err in ((sample(SIZE, SIZE, labels=(0, 3)), ModelError), (sample(SIZE, SIZE, labels=(-1,)), ModelError),
                     (sample(SIZE, SIZE, x=at_size.x[:-1]), ModelError), (sample(SIZE, SIZE, boxes=np.ones((2, 3))), ValueError)):
        msgs = []
        for fn in (lambda s: prepare_samples([s], 1, SIZE, names), lambda s: prepare_frame(s, SIZE, names)):
            with pytest.raises(err) as e:
                fn(bad)
            msgs.append(str(e.value))
        assert msgs[0] == msgs[1]
