"""The adaptation job: a crash in any step leaves the bank alone and the job retryable (and the
retry resumes from the step's saved artefacts); the gate rejects with its figures logged."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest

import adapt.job.run
from adapt.agent.runtime import JOB_KIND
from adapt.config import JobConfig
from adapt.job.run import STEPS
from adapt.agent.worker import work
from memory.registry import BankRegistry
from memory.store import Store

# what each step leaves in the job's folder (register leaves the bank entry instead)
ARTEFACTS = {"labels": "labels.json", "cache": "cache/cache.json", "train": "train.json",
             "classifier": "classifier.json", "monitor": "monitor.json", "gate": "gate.json"}


def requeue_with(agent_dir: Path, **job) -> int:
    """Replace the agent's pending job by one on the same candidate with other JobConfig fields."""
    with Store.open(agent_dir, create=False) as st:
        old = st.jobs.claim("test", kinds=[JOB_KIND])
        st.jobs.fail(old.id, "replaced by a test", owner="test")
        cfg = JobConfig(**{**old.params["job"], **job})
        return st.jobs.enqueue(JOB_KIND, old.candidate_id, {**old.params, "job": asdict(cfg)})


def fixed_scores(monkeypatch, held: dict, spread: dict | None = None) -> None:
    """Held-out mAP@0.5 per set name, the same on every bootstrap draw unless ``spread`` gives a
    set draws that alternate value +- spread (so its paired interval with a rival widens)."""
    def score(model, name, cache, draws=0, seed=0):
        d = (spread or {}).get(name, 0.0)
        return held[name], [held[name] + (d if k % 2 else -d) for k in range(draws)]
    monkeypatch.setattr(adapt.job.run, "score_set_on_cache", score)


def crash_at(step: str):
    def hook(name: str) -> None:
        if name == step:
            raise RuntimeError(f"injected before {step}")
    return hook


def bank_files(st: Store) -> list[Path]:
    return sorted(p for p in st.bank.dir.rglob("*") if p.is_file()) if st.bank.dir.exists() else []


def test_crash_in_each_step_leaves_the_bank_and_resumes(agent_copy):
    """One job crashed before every step in turn, retried after each crash: the bank never
    changes until the last run, and every artefact written once is reused (same mtime)."""
    jid = 1
    folder = agent_copy / "jobs" / str(jid)
    mtimes: dict[str, int] = {}
    for k, step in enumerate(STEPS):
        assert work(agent_copy, once=True, device="cpu", before_step=crash_at(step)) == [{"id": jid, "status": "failed"}]
        with Store.open(agent_copy, create=False) as st:
            job = st.jobs.get(jid)
            assert job.status == "failed" and f"injected before {step}" in job.error
            assert st.bank.list() == [] and st.bank.version() == 0 and bank_files(st) == []
            assert any(f"injected before {step}" in line for _, line in st.jobs.logs(jid))
            st.jobs.retry(jid)
            assert st.jobs.get(jid).status == "pending"
        for done in STEPS[:k]:  # finished before this crash: saved once, never rewritten
            if done in ARTEFACTS:
                m = (folder / ARTEFACTS[done]).stat().st_mtime_ns
                assert mtimes.setdefault(done, m) == m, f"{done} redone after a crash at {step}"
        for todo in STEPS[k:]:
            assert todo not in ARTEFACTS or not (folder / ARTEFACTS[todo]).exists()
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "done"}]
    with Store.open(agent_copy, create=False) as st:
        job = st.jobs.get(jid)
        assert job.status == "done" and job.metrics["bank_entry"] == "new-1@1"
        (entry,) = st.bank.active()
        assert (entry.name, entry.version, entry.job_id, entry.scene) == ("new-1", 1, jid, "new-1")
        assert st.bank.version() == 1 and len(st.bank.list()) == 1
        assert st.candidates.get(job.candidate_id).status == "adapted"  # the buffer became this entry
        for name in ("classifier_file", "monitor_file"):
            assert (st.root / entry.metrics[name]).is_file()
        assert BankRegistry.verify(entry).is_file()
    for step, m in mtimes.items():
        assert (folder / ARTEFACTS[step]).stat().st_mtime_ns == m


def test_gate_rejects_and_logs_its_figures(agent_copy):
    # a margin no set can beat, and a classifier that "drops" whatever it does
    jid = requeue_with(agent_copy, gate_margin=1.0, gate_max_cls_drop=-1.0)
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "rejected"}]
    with Store.open(agent_copy, create=False) as st:
        job = st.jobs.get(jid)
        assert job.status == "rejected" and job.error is None
        g = job.metrics["gate"]
        # the new set must beat both ways the agent detected this scene without it
        assert not g["accepted"] and len(g["reasons"]) == 4, g["reasons"]  # 2 rivals, no copy, classifier
        assert "does not beat the fallback" in g["reasons"][0]
        assert "does not beat the unknown-scene set x-adapter" in g["reasons"][1]
        assert g["reasons"][2].startswith("no copy of x-adapter: it does not beat the fallback")
        assert "classifier top-1 drops" in g["reasons"][3]
        assert 0.0 <= g["map50_new"] <= 1.0 and 0.0 <= g["map50_fallback"] <= 1.0
        assert g["unknown_set"] == "x-adapter" and 0.0 <= g["map50_unknown_set"] <= 1.0
        assert set(job.metrics["seconds"]) == set(STEPS[:STEPS.index("gate") + 1])  # ended at the gate
        assert job.metrics["frames_labelled"] > 0 and "old_scene_cls_acc" in job.metrics  # the steps it did run
        assert any(line.startswith("gate: new") and "rejected" in line for _, line in st.jobs.logs(jid))
        assert st.bank.list() == [] and st.bank.version() == 0 and bank_files(st) == []
        assert st.candidates.get(job.candidate_id).status == "queued"


def test_gate_keeps_a_copy_of_the_unknown_set_when_it_wins(agent_copy, queued_agent, monkeypatch):
    """The trained set loses to the unknown-scene set, which beats the fallback: the scene keeps a
    copy of that set. A crash between the gate's verdict and the copy resumes into the same copy."""
    from safetensors.torch import load_file

    from detector.checkpoint import load_set

    jid = requeue_with(agent_copy, gate_margin=0.0)
    held = {"new-2": 0.20, "agnostic": 0.30, "x-adapter": 0.50}
    fixed_scores(monkeypatch, held)
    real_save = adapt.job.run.save_set

    def crash_on_copy(model, name, path, meta=None, **kw):
        if meta and "copied_from" in meta:
            monkeypatch.setattr(adapt.job.run, "save_set", real_save)  # once
            raise RuntimeError("injected during the copy")
        return real_save(model, name, path, meta, **kw)

    monkeypatch.setattr(adapt.job.run, "save_set", crash_on_copy)
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "failed"}]
    folder = agent_copy / "jobs" / str(jid)
    with Store.open(agent_copy, create=False) as st:
        assert "injected during the copy" in st.jobs.get(jid).error
    g = json.loads((folder / "gate.json").read_text())
    assert g["accepted"] and g["adopted"] == "x-adapter" and g["map50_adopted"] == 0.50 and g["reasons"] == []
    with Store.open(agent_copy, create=False) as st:
        assert st.bank.list() == []
        st.jobs.retry(jid)
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "done"}]
    with Store.open(agent_copy, create=False) as st:
        (entry,) = st.bank.active()
        assert entry.parent == "x-adapter" and entry.metrics["adopted"] == "x-adapter"
        assert entry.metrics["map50_held"] == 0.50
        fs, info = load_set(BankRegistry.verify(entry))
    assert fs.zero_rgb and info["meta"]["copied_from"] == "x-adapter" and info["name"] == f"new-{jid}"
    trained, _ = load_set(folder / "set.safetensors")  # kept: a regrown classifier re-gates both sets
    assert not trained.zero_rgb
    ours = load_file(str(BankRegistry.verify(entry)))
    control = load_file(str(queued_agent.models / "sets" / "x-adapter.safetensors"))
    assert ours.keys() == control.keys() and all((ours[k] == control[k]).all() for k in ours)


def test_a_trained_set_that_ties_the_fallback_is_not_saved_by_the_unknown_set(agent_copy, monkeypatch):
    """Adopting needs the unknown-scene set to beat the fallback too, or the scene gains nothing."""
    jid = requeue_with(agent_copy, gate_margin=0.0)  # the fixture's agent accepts anything
    held = {"new-2": 0.20, "agnostic": 0.50, "x-adapter": 0.50}
    fixed_scores(monkeypatch, held)
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "rejected"}]
    g = json.loads((agent_copy / "jobs" / str(jid) / "gate.json").read_text())
    assert not g["accepted"] and g["adopted"] == "trained" and len(g["reasons"]) == 3  # 2 rivals, no copy


def test_pseudo_labels_never_adopt_the_unknown_set_that_made_them(agent_copy, monkeypatch):
    from adapt.job.labels import ground_truth

    jid = requeue_with(agent_copy, gate_margin=0.0, labels="pseudo")
    monkeypatch.setattr(adapt.job.run, "pseudo_labels", lambda frames, *a: [ground_truth(f) for f in frames])
    held = {f"new-{jid}": 0.20, "agnostic": 0.30, "x-adapter": 0.50}
    fixed_scores(monkeypatch, held)
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "rejected"}]
    g = json.loads((agent_copy / "jobs" / str(jid) / "gate.json").read_text())
    assert g["adopted"] == "trained" and not g["accepted"]


@pytest.mark.parametrize("x_spread, level, status, adopted", [
    (0.20, 0.95, "rejected", "trained"),  # every win is inside its interval: the fallback stays
    (0.0, 0.95, "done", "x-adapter"),  # the unknown-scene set beats the fallback on every draw
    (0.20, None, "done", "trained"),  # point values: the trained set leads, so it lands
])
def test_a_win_inside_its_interval_is_a_tie_and_keeps_what_the_agent_has(agent_copy, monkeypatch, x_spread, level,
                                                                         status, adopted):
    """The trained set leads on the held-out frames' sum but its paired interval with the
    unknown-scene set reaches below 0 (a tie): the scene keeps a copy of that set if it beats
    the fallback over its interval, else the job is rejected; on point values the lead wins."""
    jid = requeue_with(agent_copy, gate_margin=0.0, gate_level=level)
    held = {f"new-{jid}": 0.40, "agnostic": 0.20, "x-adapter": 0.35}
    fixed_scores(monkeypatch, held, spread={f"new-{jid}": 0.10, "x-adapter": x_spread})
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": status}]
    g = json.loads((agent_copy / "jobs" / str(jid) / "gate.json").read_text())
    assert g["level"] == level and g["draws"] == (0 if level is None else 200) and g["adopted"] == adopted
    if level is None:
        assert g["ci_new"] == {"fallback": None, "unknown_set": None} and g["reasons"] == []
        return
    assert g["ci_new"]["fallback"][0] > 0 > g["ci_new"]["unknown_set"][0]
    if status == "rejected":
        assert g["ci_unknown_set"]["fallback"] == [-0.05, 0.35]
        reason, no_copy = g["reasons"]
        assert "x-adapter" in reason and "at 95%" in reason and "-0.050 .." in reason, reason
        assert no_copy.startswith("no copy of x-adapter: it does not beat the fallback agnostic's 0.200 at 95%")
    else:
        assert g["ci_unknown_set"]["fallback"] == [0.15, 0.15] and g["reasons"] == []


def refine_job(agent_dir: Path, **job) -> tuple[int, int]:
    """After job 1 made new-1: its candidate reopened and queued again as a refinement of new-1."""
    with Store.open(agent_dir, create=False) as st:
        old = st.jobs.get(1)
        cand = old.candidate_id
        st.candidates.reopen(cand, {"refine": "new-1"})
        st.candidates.close(cand, "queued")
        cfg = JobConfig(**{**old.params["job"], **job})
        return st.jobs.enqueue(JOB_KIND, cand, {**old.params, "job": asdict(cfg), "refine": "new-1"}), cand


def test_a_refinement_gives_the_scene_its_next_version(agent_copy):
    assert work(agent_copy, once=True, device="cpu") == [{"id": 1, "status": "done"}]
    with Store.open(agent_copy, create=False) as st:
        scenes = st.bank.active()[0].metrics["classifier_scenes"]
    jid, cand = refine_job(agent_copy)
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "done"}]
    with Store.open(agent_copy, create=False) as st:
        (entry,) = st.bank.active()  # version 1 retired
        assert (entry.name, entry.version, entry.job_id, entry.parent) == ("new-1", 2, jid, "new-1")
        assert entry.metrics["classifier_scenes"] == scenes  # the classifier did not grow
        g = st.jobs.get(jid).metrics["gate"]
        assert 0.0 <= g["map50_current"] <= 1.0  # the current version was a rival
        assert st.candidates.get(cand).status == "adapted"
        assert st.candidates.get(cand).info == {"job": jid, "set": "new-1"}  # the reopening marks are gone
    train = json.loads((agent_copy / "jobs" / str(jid) / "train.json").read_text())
    assert train["init_from"] == "new-1"


def test_a_rejected_refinement_keeps_the_current_version(agent_copy):
    assert work(agent_copy, once=True, device="cpu") == [{"id": 1, "status": "done"}]
    jid, cand = refine_job(agent_copy, gate_margin=1.0)
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "rejected"}]
    with Store.open(agent_copy, create=False) as st:
        assert [e.ref for e in st.bank.active()] == ["new-1@1"]
        reasons = st.jobs.get(jid).metrics["gate"]["reasons"]
        assert any("does not beat the current new-1" in r for r in reasons), reasons
        assert st.candidates.get(cand).status == "adapted"  # it still backs new-1@1 and may reopen
        # the same shape as after a done job (it may reopen again), plus which refinement lost
        assert st.candidates.get(cand).info == {"job": 1, "set": "new-1", "refine_rejected": jid}


@pytest.mark.parametrize("bad", [{"epochs": 0}, {"labels": "maybe"}, {"holdout_fraction": 1.0},
                                 {"pseudo_threshold": 1.5}, {"init_from": ""},
                                 {"gate_level": 1.0}, {"gate_level": 0.0}, {"gate_draws": 0},
                                 {"val_fraction": 0.8}, {"val_fraction": -0.1}, {"holdout_gap": -1}])
def test_job_config_refuses_bad_values(bad):
    with pytest.raises(ValueError):
        JobConfig(**bad)


def test_a_job_without_enough_labels_fails_cleanly(agent_copy):
    jid = requeue_with(agent_copy, labels="import")  # nothing was imported
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "failed"}]
    with Store.open(agent_copy, create=False) as st:
        assert "import labels" in st.jobs.get(jid).error and st.bank.list() == []


def test_unknown_label_source_fails_the_job(agent_copy):
    jid = requeue_with(agent_copy, labels="none")
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "failed"}]
    with Store.open(agent_copy, create=False) as st:
        assert "cannot train a set" in st.jobs.get(jid).error


def test_init_from_the_fallback_or_a_named_set(agent_copy):
    jid = requeue_with(agent_copy, init_from="fallback", epochs=1)
    assert work(agent_copy, once=True, device="cpu")[0]["id"] == jid
    assert json.loads((agent_copy / "jobs" / str(jid) / "train.json").read_text())["init_from"] == "agnostic"
    with Store.open(agent_copy, create=False) as st:
        old = st.jobs.get(jid)
        cfg = JobConfig(**{**old.params["job"], "init_from": "mars"})
        jid2 = st.jobs.enqueue(JOB_KIND, old.candidate_id, {**old.params, "job": asdict(cfg)})
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid2, "status": "failed"}]
    with Store.open(agent_copy, create=False) as st:
        assert "init_from 'mars' is not a set" in st.jobs.get(jid2).error


@pytest.mark.parametrize("gap", [2, 50])
def test_early_stopping_has_its_own_block_apart_from_the_gate_frames(agent_copy, monkeypatch, gap):
    """train | gap | early-stopping block | gap | gate's tail, in time order; a buffer too short for
    that (gap 50) stops early on the tail, as jobs did before the split, and says so."""
    seen = {}
    real_train, real_score = adapt.job.run.train_fusion_set, adapt.job.run.score_set_on_cache

    def train(model, name, train_cache, val_cache, **kw):
        seen["train"], seen["val"] = (c.data["image_id"].tolist() for c in (train_cache, val_cache))
        return real_train(model, name, train_cache, val_cache, **kw)

    def score(model, name, cache, *a, **kw):
        seen["held"] = cache.data["image_id"].tolist()
        return real_score(model, name, cache, *a, **kw)

    monkeypatch.setattr(adapt.job.run, "train_fusion_set", train)
    monkeypatch.setattr(adapt.job.run, "score_set_on_cache", score)
    jid = requeue_with(agent_copy, val_fraction=0.2, holdout_gap=gap)
    work(agent_copy, once=True, device="cpu")
    folder = agent_copy / "jobs" / str(jid)
    order = [r["frame"] for r in json.loads((folder / "labels.json").read_text())["rows"]]  # by time
    n, t = len(order), json.loads((folder / "train.json").read_text())
    k, v = round(n * 0.25), round(n * 0.2)
    assert seen["held"] == order[n - k:] and t["held_frames"] == k
    with Store.open(agent_copy, create=False) as st:
        log = "\n".join(line for _, line in st.jobs.logs(jid))
    if gap == 2:
        assert n >= 20 and seen["val"] == order[n - k - gap - v:n - k - gap]
        assert seen["train"] == order[:n - k - 2 * gap - v] and t["train_frames"] == n - k - 2 * gap - v
        assert (t["val_frames"], t["gap_frames"]) == (v, gap) and f"early stopping on {v} frames between" in log
    else:
        assert seen["val"] == seen["held"] and seen["train"] == order[:n - k]
        assert (t["val_frames"], t["gap_frames"]) == (0, 0) and "buffer too short for its own block" in log


def test_worker_on_a_missing_agent_dir(tmp_path):
    from memory.errors import StoreError

    with pytest.raises((StoreError, FileNotFoundError)):
        work(tmp_path / "nope", once=True)
    assert not (tmp_path / "nope").exists()


def test_a_failure_after_the_registry_write_ends_the_job_done(agent_copy, monkeypatch):
    """The entry is the job's one atomic write; once it is in, a later error (here: the log line
    after it) must not leave a 'failed' job whose set the agents already load."""
    real = adapt.job.run.AdaptationJob.log

    def log(self, line):
        if line.startswith("registered"):
            raise RuntimeError("injected after register")
        real(self, line)

    monkeypatch.setattr(adapt.job.run.AdaptationJob, "log", log)
    assert work(agent_copy, once=True, device="cpu") == [{"id": 1, "status": "done"}]
    with Store.open(agent_copy, create=False) as st:
        job = st.jobs.get(1)
        assert job.metrics["bank_entry"] == "new-1@1" and "injected after register" in job.metrics["error_after_register"]
        assert [e.ref for e in st.bank.active()] == ["new-1@1"]


def test_a_classifier_registered_meanwhile_makes_the_job_regrow(agent_copy):
    """Two workers: another job's grown classifier lands while this one runs. Registering ours
    would drop the other's scene, so the job goes back to pending, and its retry grows the
    classifier on top of the other's (both new scenes kept)."""
    import shutil

    from safetensors import safe_open

    from adapt.bank_files import load_classifier, save_classifier
    from detector.checkpoint import file_sha256

    folder = agent_copy / "jobs" / "1"

    landed = []

    def other_job_lands(step: str) -> None:
        if step != "register" or landed:
            return
        landed.append(step)  # once
        with Store.open(agent_copy, create=False) as st:
            dest = st.bank.dir / "other"
            dest.mkdir(parents=True)
            mine = json.loads((folder / "classifier.json").read_text())
            for name in ("set.safetensors", "set.json", "monitor.json"):
                shutil.copyfile(folder / name, dest / name)
            arrays = json.loads((folder / "monitor.json").read_text())["arrays"]["file"]
            shutil.copyfile(folder / arrays, dest / arrays)
            with safe_open(str(folder / "classifier.safetensors"), "pt") as f:
                dims = int(f.metadata()["in_features"])
            clf = load_classifier(folder / "classifier.safetensors", dims)
            clf.scenes = mine["parent_scenes"] + ["new-99"]
            save_classifier(clf, dest / "classifier.safetensors")
            rel = lambda p: str(p.relative_to(st.root))  # noqa: E731
            st.bank.register("new-99", dest / "set.safetensors", kind="fusion", metrics={
                "trained_as": "new-99", "classifier_file": rel(dest / "classifier.safetensors"),
                "classifier_sha256": file_sha256(dest / "classifier.safetensors"),
                "monitor_file": rel(dest / "monitor.json"), "monitor_sha256": file_sha256(dest / "monitor.json")})

    assert work(agent_copy, once=True, max_jobs=1, device="cpu", before_step=other_job_lands) == [
        {"id": 1, "status": "pending"}]
    with Store.open(agent_copy, create=False) as st:
        assert [e.name for e in st.bank.active()] == ["new-99"]  # ours did not land
        assert "classifier changed" in st.jobs.get(1).error
        assert not (folder / "classifier.json").exists() and (folder / "train.json").exists()
    assert work(agent_copy, once=True, device="cpu") == [{"id": 1, "status": "done"}]
    with Store.open(agent_copy, create=False) as st:
        entry = st.bank.entry("new-1")
        assert entry.metrics["classifier_scenes"][-2:] == ["new-99", "new-1"]
        assert sorted(e.name for e in st.bank.active()) == ["new-1", "new-99"]
