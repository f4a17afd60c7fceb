"""`rgbx demo`: the whole loop on the synthetic world, from nothing.

Render a world, take the base stack with one scene held out from the zoo (or train it in the
work folder with --retrain, or when the zoo has none; a second run skips training), drive into
the held-out scene, flag it, buffer it, adapt a new
fusion set into the bank, and score the held-out scene's test frames before and after.
"""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable

from adapt.agent.runtime import Agent
from adapt.study.drive_eval import drive_map50
from adapt.study.stages import Stages, adapted_model, agent_config, ensure_base, plan_world
from adapt.agent.sources import spec_source
from adapt.zoo import check, materialize, shipped, stack_name
from detector.checkpoint import load_models
from detector.evaluate import evaluate, paired_gain
from detector.model import resolve_device
from scenarios.loso import get_plan

Log = Callable[[str], None]


def run_demo(work: Path, plan_name: str = "demo", hidden: str = "night", labels: str = "gt", device: str = "auto",
             log: Log | None = None, progress=None, on_frame=None, retrain: bool = False) -> dict:
    """``retrain``: train the base stack in ``work`` even when the zoo ships it (adapt/zoo.py)."""
    log = log or (lambda line: None)
    plan = get_plan(plan_name)
    plan.check_hidden(hidden)
    work = Path(work)
    name = stack_name(plan.name, hidden)
    from_zoo = not retrain and name in shipped()
    if from_zoo:
        check(name)  # a stale stack is refused before anything is written
    st = Stages(log)
    with st.stage("render world"):
        ds = plan_world(plan, work / "world", progress)
    if from_zoo:
        with st.stage(f"base stack: shipped zoo stack {name}"):
            models = materialize(name, work / "zoo" / name)
        log(f"  using the shipped stack {name} (`rgbx zoo show {name}`; --retrain trains it here instead)")
    else:
        with st.stage("train base stack (cached after the first run)"):
            models = ensure_base(ds, work / f"models-without-{hidden}", plan.preset, exclude=hidden,
                                 score=plan.novelty_score, hysteresis=plan.hysteresis, device=device,
                                 progress=progress, max_epochs=plan.max_epochs,
                                 stage=lambda part, what: log(f"  {part}: {what}"))
    agent_dir = work / f"agent-{labels}"
    if agent_dir.exists():
        shutil.rmtree(agent_dir)  # every demo drives a fresh agent over the same base
    cfg = agent_config(plan, labels)
    with st.stage("drive, flag, buffer, adapt"):
        agent = Agent(models, agent_dir, cfg, adapt="inline", device=device, log=log)
        try:
            summary = agent.run(spec_source(plan.drive(hidden)), on_frame=on_frame)
            on_road = drive_map50(agent.store.frames(), ds.class_names, seed=plan.seed)
        finally:
            agent.close()
    test = ds.indices({hidden}, "test")
    with st.stage("evaluate held-out scene"):
        base = load_models(models, resolve_device(device))
        before = evaluate(base, ds, ["agnostic", "adaptive"], indices=test, min_confidence=cfg.min_confidence)
        after = evaluate(adapted_model(models, agent_dir, device), ds, ["adaptive"], indices=test,
                         min_confidence=cfg.min_confidence)
    job = summary["jobs"][-1] if summary["jobs"] else None
    return {
        "hidden": hidden, "plan": plan.name, "preset": plan.preset, "labels": labels,
        "stack": name if from_zoo else "retrained", "models": str(models),
        "map50_hidden": {"before": before["map50"]["agnostic"]["all"],
                         "before_adaptive": before["map50"]["adaptive"]["all"],
                         "after": after["map50"]["adaptive"]["all"],
                         "ci95_before": before["ci95_map50"]["agnostic"]["all"],
                         "ci95_after": after["ci95_map50"]["adaptive"]["all"],
                         # same test images and bootstrap draws: the interval of the gain itself
                         "gain_paired": paired_gain(after, "adaptive", before, "agnostic", "all")},
        "routing_after": after["routing"]["adaptive"], "test_frames": len(test),
        "job": job, "bank": summary["bank"], "drive": {k: summary[k] for k in ("frames", "flagged", "fps")},
        "candidates": summary["candidates"], "seconds": st.seconds, "work": str(work),
        # what the car detected while driving (the hidden segment includes the job's training frames)
        "on_road_map50": {k: v for k, v in on_road.items() if k in (hidden, "all")},
        "unknown_set": cfg.unknown_route,
    }
