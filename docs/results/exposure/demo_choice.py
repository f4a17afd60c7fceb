"""Choose the demo plan's hidden stretch and trigger on VALIDATION stills: run `rgbx demo`'s loop
with each variant of the `demo` plan and score the adapted bank (adaptive routing) and the
fallback on the hidden scene's val stills (test stills are not read).

    python docs/results/exposure/demo_choice.py WORK HIDDEN_FRAMES:TRIGGER [...]
                                                [--module xnorm|set]

Each variant runs in WORK/hHIDDEN-tTRIGGER (the world and the zoo stack are shared through
symlinks, so they are rendered and copied once). Seeds: the plan's.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

import scenarios.loso as loso
from adapt.study.demo import run_demo
from adapt.study.stages import adapted_model, agent_config, plan_world
from detector.checkpoint import load_models
from detector.evaluate import evaluate, format_gain, paired_gain

args = [a for a in sys.argv[1:] if not a.startswith("--")]
module = "xnorm"
for a in sys.argv[1:]:
    if a.startswith("--module="):
        module = a.split("=", 1)[1]
if len(args) < 2:
    sys.exit(__doc__.split("\n\n")[1])
torch.set_num_threads(1)
work = Path(args[0])
base_plan = loso.PLANS["demo"]
hidden = "night"
rows = []
for spec in args[1:]:
    h, t = (int(v) for v in spec.split(":"))
    plan = dataclasses.replace(base_plan, hidden_frames=h, trigger_frames=t, job={**base_plan.job, "module": module})
    loso.PLANS["demo"] = plan  # run_demo reads the plan by name; the zoo stack still matches (same world, recipe)
    d = work / f"h{h}-t{t}-{module}"
    d.mkdir(parents=True, exist_ok=True)
    if not (d / "world").exists() and (work / "world").exists():
        (d / "world").symlink_to((work / "world").resolve())
    t0 = time.perf_counter()
    res = run_demo(d, "demo", hidden, "gt", "cpu", log=lambda line: None)
    wall = time.perf_counter() - t0
    ds = plan_world(plan, d / "world")
    val = ds.indices({hidden}, "val")
    conf = agent_config(plan, "gt").min_confidence
    before = evaluate(load_models(Path(res["models"]), "cpu"), ds, ["agnostic"], indices=val, min_confidence=conf)
    after = evaluate(adapted_model(Path(res["models"]), d / "agent-gt", "cpu"), ds, ["adaptive"], indices=val,
                     min_confidence=conf)
    job = res["job"] or {}
    g = paired_gain(after, "adaptive", before, "agnostic", "all")
    rows.append({"hidden_frames": h, "trigger_frames": t, "module": module, "job": job.get("status"),
                 "val_before": before["map50"]["agnostic"]["all"], "val_after": after["map50"]["adaptive"]["all"],
                 "val_gain": g, "wall_s": round(wall, 1), "seconds": res["seconds"]})
    print(f"| {h} | {t} | {module} | {job.get('status')} | {before['map50']['agnostic']['all']:.3f} | "
          f"{after['map50']['adaptive']['all']:.3f} | {format_gain(g)} | {wall:.0f} s |", flush=True)
(work / f"choice-{module}.json").write_text(json.dumps(rows, indent=1))
