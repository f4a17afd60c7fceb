"""Which set should detect while the monitor calls a frame unknown?

Usage: python drive.py MODELS WORLD HIDDEN UNKNOWN_SET OUT   (UNKNOWN_SET: fallback | x-adapter)
Drives a fresh agent (the `demo` plan's drive and agent settings, gt labels, inline job) over the
base stack MODELS and scores what it detected on the road (`adapt.study.drive_eval`): per true scene,
and the hidden scene's frames split by the monitor's state at that frame. Prints one JSON line."""
import json
import shutil
import sys
from pathlib import Path

import torch

from adapt.agent.runtime import Agent
from adapt.study.drive_eval import drive_map50
from adapt.study.stages import agent_config
from adapt.agent.sources import spec_source
from scenarios.loso import get_plan

torch.set_num_threads(1)
models, world, hidden, unknown_set, out = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4], Path(sys.argv[5])
plan = get_plan("demo")
cfg = agent_config(plan, "gt")
cfg.unknown_set = None if unknown_set == "fallback" else unknown_set
shutil.rmtree(out, ignore_errors=True)
agent = Agent(models, out, cfg, adapt="inline", device="cpu", log=lambda line: None)
try:
    summary = agent.run(spec_source(plan.drive(hidden)))
    frames = agent.store.frames()
    names = agent.model.class_names
finally:
    agent.close()
by_scene = drive_map50(frames, names)
by_state = drive_map50([f for f in frames if f.true_scene == hidden], names,
                       group=lambda f: "unknown" if f.flagged else "known")
print(json.dumps({"hidden": hidden, "unknown_set": unknown_set, "jobs": [j["status"] for j in summary["jobs"]],
                  "flagged": summary["flagged"], "by_scene": by_scene, "hidden_by_state": by_state}))
