"""Which set should a new scene's set start from, on a scene the detectors never saw?

Usage: python init_from.py MODELS WORLD HIDDEN INIT_FROM OUT
Drives a fresh agent (the `demo` plan's drive and agent settings, gt labels, job started from
INIT_FROM) over the base stack MODELS, then scores the hidden scene's VALIDATION stills (never the
test split): the adapted agent's `adaptive` against the baseline's `agnostic`, `x-adapter` and
`x`, with paired bootstrap intervals. Prints one JSON line."""
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from adapt.agent.runtime import Agent
from adapt.study.stages import adapted_model, agent_config, plan_world
from adapt.agent.sources import spec_source
from detector.checkpoint import load_models
from detector.evaluate import evaluate, paired_gain
from scenarios.loso import get_plan

torch.set_num_threads(1)
models, world, hidden, init_from, out = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4], Path(sys.argv[5])
plan = get_plan("demo")
cfg = agent_config(plan, "gt")
cfg.job = replace(cfg.job, init_from=init_from)
ds = plan_world(plan, world)
shutil.rmtree(out, ignore_errors=True)
t = time.time()
agent = Agent(models, out, cfg, adapt="inline", device="cpu", log=lambda line: None)
try:
    summary = agent.run(spec_source(plan.drive(hidden)))
finally:
    agent.close()
val = ds.indices({hidden}, "val")
before = evaluate(load_models(models, "cpu"), ds, ["agnostic", "x-adapter", "x"], indices=val,
                  min_confidence=cfg.min_confidence)
after = evaluate(adapted_model(models, out, "cpu"), ds, ["adaptive"], indices=val, min_confidence=cfg.min_confidence)
job = summary["jobs"][0] if summary["jobs"] else {}
print(json.dumps({
    "hidden": hidden, "init_from": init_from, "val_frames": len(val),
    "before": {m: before["map50"][m]["all"] for m in ("agnostic", "x-adapter", "x")},
    "after": after["map50"]["adaptive"]["all"],
    "after_minus": {m: paired_gain(after, "adaptive", before, m, "all") for m in ("agnostic", "x-adapter", "x")},
    "jobs": [j["status"] for j in summary["jobs"]], "routing": after["routing"]["adaptive"],
    "gate": (job.get("metrics") or {}).get("gate"), "seconds": round(time.time() - t, 1)}))
