"""Leave-one-scene-out runner (`rgbx loso`): does the loop learn a scene it never saw?

Per hidden scene H: a baseline base stack trained without H drives through a drive that enters
H, flags it, buffers it and adapts a new fusion set; the adapted agent is then scored on the
TEST split (stills rendered from other seeds than the drive) against the baseline and against an
oracle stack trained with every scene. Every stage leaves a JSON file under ``out`` and is
skipped when it is there, so an interrupted study resumes. Tables and figures: adapt.study.loso_report.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from adapt.agent.runtime import Agent
from adapt.novelty.base_fit import monitor_evidence
from adapt.study.drive_eval import drive_map50
from adapt.envinfo import environment
from adapt.study.stages import (Stages, adapted_model, agent_config, cached_json, ensure_base,
                                plan_world, write_json)
from adapt.novelty.monitor import SCORES
from adapt import zoo
from adapt.agent.sources import spec_source
from detector.checkpoint import file_sha256, load_models
from detector.data import make_batch, prepare
from detector.evaluate import evaluate, paired_gain, paired_verdict
from detector.model import RGBXDetector, resolve_device
from memory.store import Store
from scenarios.errors import DataError
from scenarios.loso import PROTOCOLS, LosoPlan

Log = Callable[[str], None]
Progress = Callable[[int, int, str], None]

LABEL_ARMS = ("gt", "pseudo")
BASE_MODES = ("rgb", "x", "x-adapter", "agnostic", "adaptive")  # the method rows of the paper's table
RECOVERY_NULL = ("recovery is null when the oracle does not beat the baseline's agnostic set on the hidden scene "
                 "(denominator <= 0, or its paired 95 % interval includes 0): there is nothing to recover; "
                 "and when no set joined the bank: the model is the baseline's, so any gain is its own routing")


# ----------------------------------------------------------------------------------- inputs
def resolve_hidden(plan: LosoPlan, hide: str) -> list[str]:
    """``all`` -> every scene of the plan; else a comma list of the plan's scenes."""
    names = list(plan.scenes) if hide == "all" else [h.strip() for h in hide.split(",") if h.strip()]
    if not names:
        raise DataError("--hide needs a scene name or 'all'")
    return [plan.check_hidden(h) for h in dict.fromkeys(names)]


def resolve_labels(labels: str) -> list[str]:
    arms = list(LABEL_ARMS) if labels == "both" else [labels]
    bad = [a for a in arms if a not in LABEL_ARMS]
    if bad:
        raise DataError(f"--labels {bad[0]!r} unknown (choose from gt, pseudo, both)")
    return arms


def resolve_protocol(plan: LosoPlan, protocol: str | None) -> LosoPlan:
    if protocol is None:
        return plan
    if protocol not in PROTOCOLS:
        raise DataError(f"LOSO protocol {protocol!r} unknown (choose from {', '.join(PROTOCOLS)})")
    return plan.with_(protocol=protocol)


# ---------------------------------------------------------------------------------- helpers
def _slim(res: dict) -> dict:
    """The parts of an evaluate() result the report uses (drops per-class APs and COCO extras)."""
    out = {k: res[k] for k in ("modes", "scenes", "images", "map50", "ci95_map50", "diff_map50", "routing",
                               "classifier_top1", "min_confidence", "n_boot")}
    out["draws"] = {k: [None if v is None else round(v, 5) for v in d] for k, d in res["draws"].items()}
    return out


def _weighted_top1(ev: dict, scenes: list[str]) -> float | None:
    """Classifier top-1 over the frames of ``scenes`` (per-scene values weighted by frame count)."""
    have = [s for s in scenes if s in ev["classifier_top1"]]
    n = sum(ev["images"][s] for s in have)
    if not n:
        return None
    return round(sum(ev["classifier_top1"][s] * ev["images"][s] for s in have) / n, 4)


def recovery(after: float | None, baseline: float | None, oracle: float | None) -> float | None:
    """(after - baseline) / (oracle - baseline); None when undefined (see RECOVERY_NULL)."""
    if after is None or baseline is None or oracle is None or oracle - baseline <= 0:
        return None
    return round((after - baseline) / (oracle - baseline), 4)


def arm_recovery(after: float | None, baseline: float | None, oracle: float | None, oracle_gap: dict | None,
                 new_sets: list[str]) -> tuple[float | None, str | None]:
    """An arm's recovery and why it is null (RECOVERY_NULL). A rejected job leaves the baseline's
    model, whose classifier routing of the hidden scene must not be reported as recovery."""
    if paired_verdict(oracle_gap) in ("tie", "lower"):
        return None, "no_oracle_gap"
    if not new_sets:
        return None, "nothing_adapted"
    r = recovery(after, baseline, oracle)
    return r, None if r is not None else "no_oracle_gap"


@torch.no_grad()
def mean_attention(model: RGBXDetector, ds, indices: list[int], set_name: str, batch_size: int = 16) -> list:
    """Channel attention of ``set_name`` averaged over the frames ``indices``: (L, 2C) nested list
    (columns [:C] RGB channels, [C:] X channels)."""
    ps = prepare(ds, indices, model.image_size)
    total, n = None, 0
    for a in range(0, len(ps), batch_size):
        b = make_batch(ps, range(a, min(len(ps), a + batch_size)))
        feats = model.frozen_features(b.rgb.to(model.device), b.x.to(model.device))
        att = model.channel_attention(feats, set_name)  # (L, B, 2C)
        s = att.sum(axis=1)
        total = s if total is None else total + s
        n += att.shape[1]
    return np.round(total / max(n, 1), 5).tolist()


def segments_of(plan: LosoPlan, hidden: str) -> list[dict]:
    """The drive's segments as frame ranges [start, end)."""
    out, start = [], 0
    for seg in plan.drive(hidden).segments:
        out.append({"scene": seg.scene, "start": start, "end": start + seg.frames, "hidden": seg.scene == hidden})
        start += seg.frames
    return out


def cached_for(path: Path, key: dict, compute: Callable[[], dict]) -> dict:
    """cached_json whose result is recomputed when ``key`` (what it was computed from) changed."""
    path = Path(path)
    if path.is_file() and json.loads(path.read_text()).get("key") != json.loads(json.dumps(key, default=str)):
        path.unlink()
    return cached_json(path, lambda: {**compute(), "key": key})


# ------------------------------------------------------------------------------------ stages
def drive_arm(plan: LosoPlan, hidden: str, models: Path, agent_dir: Path, labels: str, device: str,
              log: Log) -> dict:
    """Drive a fresh agent over the baseline through ``plan.drive(hidden)``, adapting inline;
    returns the drive summary, the per-frame trace and the job's metrics."""
    if agent_dir.exists():
        shutil.rmtree(agent_dir)  # an interrupted drive restarts from a fresh agent
    cfg = agent_config(plan, labels)
    agent = Agent(models, agent_dir, cfg, adapt="inline", device=device, log=log)
    trace: dict = {k: [] for k in ("index", "novelty", "smoothed", "threshold", "state", "set", "candidate",
                                   "event", "scene")}

    def on_frame(r) -> None:
        for k, v in (("index", r.index), ("novelty", round(r.novelty, 5)), ("smoothed", round(r.smoothed, 5)),
                     ("threshold", round(float(agent.monitor.threshold_), 5)), ("state", r.state),
                     ("set", r.set_name), ("candidate", r.candidate), ("event", r.event), ("scene", r.scene)):
            trace[k].append(v)

    try:
        summary = agent.run(spec_source(plan.drive(hidden)), on_frame=on_frame)
        jobs = [{"id": j.id, "status": j.status, "candidate": j.candidate_id, "metrics": j.metrics, "error": j.error}
                for j in agent.store.jobs.list()]
    finally:
        agent.close()
    return {"summary": summary, "trace": trace, "jobs": jobs, "config": cfg.to_dict()}


def _on_road(agent_dir: Path, ds, seed: int) -> dict:
    """mAP@0.5 of the detections the agent logged while driving, per true scene (seconds of
    bootstrap: cached beside the drive)."""
    with Store.open(agent_dir, create=False, readonly=True) as store:
        return drive_map50(store.frames(), ds.class_names, seed=seed)


def drive_facts(plan: LosoPlan, hidden: str, drive: dict) -> dict:
    """What the drive did, per segment: frames flagged, candidates opened (an unknown stretch
    that reopened the candidate of a scene a job made counts as reopened, not opened)."""
    tr, segs = drive["trace"], segments_of(plan, hidden)
    opened, reopened, had = [], [], set()
    for i, e, c in zip(tr["index"], tr["event"], tr["candidate"]):
        if e == "enter":
            (reopened if c is not None and c in had else opened).append(i)
        had.add(c)
    per_seg = []
    for s in segs:
        idx = [k for k, i in enumerate(tr["index"]) if s["start"] <= i < s["end"]]
        per_seg.append({**s, "flagged": round(float(np.mean([tr["state"][k] == "unknown" for k in idx])), 4)
                        if idx else None, "opened": sum(s["start"] <= i < s["end"] for i in opened),
                        "reopened": sum(s["start"] <= i < s["end"] for i in reopened)})
    hid = [s for s in per_seg if s["hidden"]]
    jobs = drive["jobs"]
    queued = {j["candidate"] for j in jobs}
    cands = drive["summary"]["candidates"]
    return {"segments": per_seg, "candidates_opened": len(opened), "candidates_reopened": len(reopened),
            "candidates_hidden": sum(s["opened"] for s in hid),
            "candidates_known": sum(s["opened"] for s in per_seg if not s["hidden"]),
            "frames_buffered": sum(c["count"] for c in cands if c["id"] in queued),
            "flagged": drive["summary"]["flagged"], "frames": drive["summary"]["frames"],
            "fps": drive["summary"]["fps"]}


def from_zoo(plan: LosoPlan, hidden: str | None, dest: Path, use: bool, log: Log) -> None:
    """Fill a stage folder that does not exist yet from the zoo's stack for ``plan`` (never over
    a folder that holds a stack already: its cached evaluations belong to it)."""
    if use and not dest.exists() and (name := zoo.matching(plan, hidden, log)) is not None:
        zoo.materialize(name, dest)
        log(f"  {'oracle' if hidden is None else hidden + ' baseline'}: the shipped zoo stack {name}")


def baseline_stages(plan: LosoPlan, ds, hidden: str, out: Path, oracle: Path | None, st: Stages, device: str,
                    log: Log, progress: Progress | None, use_zoo: bool = True) -> tuple[Path, dict, dict]:
    """The stages of one hidden scene that come before any drive: its baseline stack (``oracle``:
    where a paper-protocol baseline takes its detectors from), that stack's evaluation and the
    novelty evidence. Returns (models dir, evaluation, novelty)."""
    hdir = out / hidden
    test = ds.indices(split="test")
    cfg = agent_config(plan, "gt")  # for min_confidence: the same in every label arm
    with st.stage(f"{hidden}: baseline base stack without {hidden} ({plan.protocol} protocol)"):
        from_zoo(plan, hidden, hdir / "baseline", use_zoo and plan.protocol == "deploy", log)
        models = ensure_base(ds, hdir / "baseline", plan.preset, exclude=hidden, score=plan.novelty_score,
                             hysteresis=plan.hysteresis, device=device, progress=progress,
                             branches_from=oracle if plan.protocol == "paper" else None,
                             max_epochs=plan.max_epochs, stage=lambda name, what: log(f"  {name}: {what}"))
    with st.stage(f"{hidden}: evaluate baseline"):
        base_eval = cached_json(hdir / "eval_baseline.json", lambda: _slim(evaluate(
            load_models(models, resolve_device(device)), ds, BASE_MODES, indices=test,
            min_confidence=cfg.min_confidence, seed=plan.seed, progress=progress)))
    with st.stage(f"{hidden}: novelty evidence ({hidden} vs known, test split)"):
        nov = cached_json(hdir / "novelty.json", lambda: monitor_evidence(
            load_models(models, resolve_device(device)), ds, novel=[hidden], split="test", seed=plan.seed))
    return models, base_eval, nov


def run_hidden(plan: LosoPlan, ds, hidden: str, arms: list[str], out: Path, oracle: Path, oracle_eval: dict,
               st: Stages, device: str, log: Log, progress: Progress | None, use_zoo: bool = True) -> dict:
    """Every stage for one hidden scene; returns its results.json entry."""
    hdir = out / hidden
    known = plan.known(hidden)
    test = ds.indices(split="test")
    test_h = ds.indices({hidden}, "test")
    cfg = agent_config(plan, arms[0])
    models, base_eval, nov = baseline_stages(plan, ds, hidden, out, oracle, st, device, log, progress, use_zoo)
    scores = nov["per_scene"][hidden]
    entry: dict = {
        "hidden": hidden, "known": known, "protocol": plan.protocol, "test_frames": {"hidden": len(test_h),
                                                                                    "all": len(test)},
        "novelty": {"score": plan.novelty_score, "auroc": scores[plan.novelty_score]["auroc"],
                    "fpr95": scores[plan.novelty_score]["fpr95"],
                    "scores": {k: {"auroc": v["auroc"], "fpr95": v["fpr95"]} for k, v in scores.items()}},
        "baseline": {m: {"map50_hidden": base_eval["map50"][m].get(hidden), "map50_all": base_eval["map50"][m]["all"],
                         "ci95_hidden": base_eval["ci95_map50"][m].get(hidden),
                         "ci95_all": base_eval["ci95_map50"][m]["all"]} for m in base_eval["modes"]},
        "oracle": {m: {"map50_hidden": oracle_eval["map50"][m].get(hidden), "map50_all": oracle_eval["map50"][m]["all"],
                       "ci95_hidden": oracle_eval["ci95_map50"][m].get(hidden),
                       "ci95_all": oracle_eval["ci95_map50"][m]["all"]} for m in oracle_eval["modes"]},
        "baseline_per_scene": {"map50": base_eval["map50"], "ci95_map50": base_eval["ci95_map50"],
                               "classifier_top1": base_eval["classifier_top1"]},
        "arms": {},
    }
    base_sets = set(load_models(models, resolve_device("cpu")).sets)
    for arm in arms:
        adir = hdir / f"arm-{arm}"
        key = {"monitor_sha256": file_sha256(models / "monitor.json"), "drive": plan.drive(hidden).to_dict(),
               "agent": agent_config(plan, arm).to_dict()}
        with st.stage(f"{hidden}/{arm}: drive {plan.drive(hidden).frames} frames, flag, buffer, adapt inline"):
            drive = cached_for(adir / "drive.json", key, lambda: drive_arm(plan, hidden, models, adir / "agent", arm,
                                                                           device, log))
        facts = drive_facts(plan, hidden, drive)
        with st.stage(f"{hidden}/{arm}: score what the agent detected on the road"):
            on_road = cached_for(adir / "on_road.json", key, lambda: {"map50": _on_road(adir / "agent", ds, plan.seed)})
        done = [j for j in drive["jobs"] if j["status"] == "done"]
        new_sets = [s for s in drive["summary"]["bank"] if s not in base_sets]
        with st.stage(f"{hidden}/{arm}: evaluate the adapted agent"):
            def after_eval() -> dict:
                model = adapted_model(models, adir / "agent", device)
                ev = _slim(evaluate(model, ds, ["adaptive"], indices=test, min_confidence=cfg.min_confidence,
                                    seed=plan.seed, progress=progress))
                pairs = [(s, s) for s in known if s in model.sets] + [(hidden, n) for n in new_sets]
                ev["attention"] = {name: {"scene": scene, "frames": len(ds.indices({scene}, "test")),
                                          "mean": mean_attention(model, ds, ds.indices({scene}, "test"), name)}
                                   for scene, name in pairs}
                return ev
            after = cached_for(adir / "eval_after.json", key, after_eval)
        entry["arms"][arm] = arm_entry(hidden, known, base_eval, after, oracle_eval, drive, facts, done, new_sets)
        entry["arms"][arm]["drive_map50"] = on_road["map50"]
    first = entry["arms"][arms[0]]
    b, o = entry["baseline"], entry["oracle"]
    for key in ("map50_hidden", "map50_all"):
        entry[key] = {"rgb": b["rgb"][key], "x": b["x"][key], "x-adapter": b.get("x-adapter", {}).get(key),
                      "agnostic": b["agnostic"][key], "adaptive": b["adaptive"][key], "after": first[key],
                      "oracle": o["adaptive"][key]}
    for k in ("recovery", "recovery_null", "old_scene_cls_acc", "adapt_seconds", "frames_buffered", "labels", "routing_hidden_to_new",
              "job_status", "candidates_hidden", "backward_transfer"):
        entry[k] = first[k]
    entry["recovery_null_means"] = RECOVERY_NULL
    entry["arm_of_top_level"] = arms[0]
    return entry


def arm_entry(hidden: str, known: list[str], base_eval: dict, after: dict, oracle_eval: dict, drive: dict,
              facts: dict, done: list[dict], new_sets: list[str]) -> dict:
    """One label arm's numbers (the adapted agent vs the baseline it started from)."""
    m = done[-1]["metrics"] if done else (drive["jobs"][-1]["metrics"] if drive["jobs"] else {})
    job = drive["jobs"][-1] if drive["jobs"] else None
    aft = after["map50"]["adaptive"]
    routing = after["routing"]["adaptive"].get(hidden, {})
    n_h = sum(routing.values())
    to_new = sum(v for k, v in routing.items() if k in new_sets)
    before_scene = base_eval["map50"]["adaptive"]
    per_scene_before = {s: before_scene.get(s) for s in base_eval["scenes"] + ["all"]}
    per_scene_after = {s: aft.get(s) for s in after["scenes"] + ["all"]}
    deltas = [per_scene_after[s] - per_scene_before[s] for s in known
              if per_scene_after.get(s) is not None and per_scene_before.get(s) is not None]
    seconds = m.get("seconds") or {}
    # every job's time (a refinement's too, and a rejected one's: it was spent adapting)
    spent = [v for j in drive["jobs"] for v in ((j.get("metrics") or {}).get("seconds") or {}).values()]
    oracle_gap = paired_gain(oracle_eval, "adaptive", base_eval, "agnostic", hidden)
    rec, null = arm_recovery(aft.get(hidden), base_eval["map50"]["agnostic"].get(hidden),
                             oracle_eval["map50"]["adaptive"].get(hidden), oracle_gap, new_sets)
    return {
        "map50_hidden": aft.get(hidden), "ci95_hidden": after["ci95_map50"]["adaptive"].get(hidden),
        "map50_all": aft["all"], "ci95_all": after["ci95_map50"]["adaptive"]["all"],
        "paired": {"hidden_vs_baseline_agnostic": paired_gain(after, "adaptive", base_eval, "agnostic", hidden),
                   "all_vs_baseline_adaptive": paired_gain(after, "adaptive", base_eval, "adaptive", "all"),
                   "all_vs_oracle_adaptive": paired_gain(after, "adaptive", oracle_eval, "adaptive", "all")},
        "recovery": rec, "recovery_null": null,
        "oracle_gap_hidden": oracle_gap,
        "old_scene_cls_acc": {"before": _weighted_top1(base_eval, known), "after": _weighted_top1(after, known),
                              "job_replay_before": (m.get("old_scene_cls_acc") or {}).get("before"),
                              "job_replay_after": (m.get("old_scene_cls_acc") or {}).get("after")},
        "routing_hidden": routing, "routing_hidden_to_new": round(to_new / n_h, 4) if n_h else None,
        "new_sets": new_sets, "bank": drive["summary"]["bank"],
        "job_status": job["status"] if job else None, "jobs": [{k: j[k] for k in ("id", "status", "error")}
                                                              for j in drive["jobs"]],
        "gate": m.get("gate"), "adapt_seconds": round(float(sum(spent)), 2) if spent else None,
        "adapt_seconds_split": seconds,
        "labels": {"source": m.get("labels"), "frames": m.get("frames_labelled"), "boxes": m.get("boxes"),
                   "pseudo_quality": m.get("pseudo_quality")},
        "frames_buffered": facts["frames_buffered"], "candidates_hidden": facts["candidates_hidden"],
        "candidates_known": facts["candidates_known"], "candidates_opened": facts["candidates_opened"],
        "candidates_reopened": facts["candidates_reopened"],
        "drive": facts,
        "forgetting": {"before": per_scene_before, "after": per_scene_after,
                       "ci95_before": base_eval["ci95_map50"]["adaptive"],
                       "ci95_after": after["ci95_map50"]["adaptive"]},
        "backward_transfer": round(float(np.mean(deltas)), 4) if deltas else None,
        "attention": after.get("attention", {}),
        "trace": drive["trace"],
    }


# -------------------------------------------------------------------------------------- study
# parts of a study that can run on their own: "world" renders the stills; "oracle" adds the oracle
# stack and its evaluation; "baselines" adds each hidden scene's baseline stack, its evaluation and
# novelty evidence (deploy protocol only: a paper-protocol baseline takes the oracle's detectors).
# In two processes at once, "oracle" and "baselines" use both cores (render the world first).
ONLY = ("world", "oracle", "baselines")


def run_loso(plan: LosoPlan, hidden: list[str], labels: list[str], out: Path, protocol: str | None = None,
             device: str = "auto", log: Log | None = None, progress: Progress | None = None,
             only: str | None = None, use_zoo: bool = True) -> dict:
    """The whole study; writes ``out/results.json``, ``out/report.md`` and figures; returns the
    results object. Inputs are validated before anything is written. ``only`` (one of ONLY)
    runs that part and returns {"only", "seconds"}; a later whole run finds it cached.
    ``use_zoo``: a fresh folder takes the oracle and deploy baselines from the zoo when it ships
    this plan's (adapt/zoo.py); False trains them."""
    log = log or (lambda line: None)
    plan = resolve_protocol(plan, protocol)
    if only is not None and only not in ONLY:
        raise DataError(f"--only {only!r} unknown (choose from {', '.join(ONLY)})")
    if only == "baselines" and plan.protocol == "paper":
        raise DataError("--only baselines needs --protocol deploy: a paper-protocol baseline takes its "
                        "detectors from the oracle (run --only oracle, then the whole study)")
    hidden = [plan.check_hidden(h) for h in hidden]
    if plan.novelty_score not in SCORES:
        raise DataError(f"LOSO plan {plan.name!r}: novelty score {plan.novelty_score!r} unknown "
                        f"(choose from {', '.join(SCORES)})")
    arms = list(dict.fromkeys(a for arm in labels for a in resolve_labels(arm)))
    if not hidden or not arms:
        raise DataError("LOSO needs at least one hidden scene and one label arm")
    out = Path(out)
    st = Stages(log)
    with st.stage("render world (all scenes, train/val/test)"):
        ds = plan_world(plan, out / "world", progress)
    if only == "baselines":
        for h in hidden:
            baseline_stages(plan, ds, h, out, None, st, device, log, progress, use_zoo)
    if only in ("world", "baselines"):
        return {"only": only, "seconds": st.seconds}
    with st.stage("oracle base stack (every scene)"):
        from_zoo(plan, None, out / "oracle", use_zoo, log)
        oracle = ensure_base(ds, out / "oracle", plan.preset, score=plan.novelty_score, device=device,
                             hysteresis=plan.hysteresis, progress=progress,
                             max_epochs=plan.max_epochs, stage=lambda name, what: log(f"  {name}: {what}"))
    with st.stage("evaluate oracle"):
        cfg = agent_config(plan, arms[0])
        oracle_eval = cached_json(out / "eval_oracle.json", lambda: _slim(evaluate(
            load_models(oracle, resolve_device(device)), ds, BASE_MODES, indices=ds.indices(split="test"),
            min_confidence=cfg.min_confidence, seed=plan.seed, progress=progress)))
    if only == "oracle":
        return {"only": only, "seconds": st.seconds}
    runs = {h: run_hidden(plan, ds, h, arms, out, oracle, oracle_eval, st, device, log, progress, use_zoo)
            for h in hidden}
    results = {
        "plan": plan.to_dict(), "protocol": plan.protocol, "protocol_means": PROTOCOLS[plan.protocol],
        "hidden": hidden, "label_arms": arms,
        "seeds": {"world": plan.seed, "drive": plan.drive(hidden[0]).seed, "adaptation": [plan.seed],
                  "bootstrap": plan.seed, "count": plan.seeds},
        "test_split": "test", "min_confidence": cfg.min_confidence, "novelty_score": plan.novelty_score,
        "oracle": {"map50": oracle_eval["map50"], "ci95_map50": oracle_eval["ci95_map50"]},
        "runs": runs, "seconds": st.seconds,
        "stacks": {"oracle": zoo.source_of(oracle), **{h: zoo.source_of(out / h / "baseline") for h in hidden}},
        "env": environment(),  # this invocation's host: figures move with CPU kernels and threads
    }
    from adapt.study.loso_report import write_report

    first = out / "seconds_first_run.json"  # what each stage took when it was computed
    old = json.loads(first.read_text()) if first.is_file() else {}
    results["seconds_first_run"] = {**st.seconds, **old}
    with st.stage("report"):
        write_report(results, out)
    results["seconds"] = st.seconds  # this invocation (cached stages take ~0 s)
    results["seconds_first_run"].setdefault("report", st.seconds["report"])
    write_json(first, results["seconds_first_run"])
    write_json(out / "results.json", public(results))  # rewritten each run: it summarises the cached stages
    return results


BULKY = ("trace", "attention")  # per-frame / per-channel arrays: in each arm's drive.json / eval_after.json


def public(results: dict) -> dict:
    """results.json's object: everything but the bulky arrays (their files are named instead)."""
    runs = {}
    for h, run in results["runs"].items():
        arms = {a: {k: v for k, v in e.items() if k not in BULKY} | {"files": [f"{h}/arm-{a}/drive.json",
                                                                              f"{h}/arm-{a}/eval_after.json"]}
                for a, e in run["arms"].items()}
        runs[h] = {**run, "arms": arms}
    return {**results, "runs": runs}
