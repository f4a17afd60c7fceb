"""Dev experiment (not product code): rgbx demo's drive+job on the cached base, several variants."""
import json, shutil, sys, time
from dataclasses import replace
from pathlib import Path
import torch
torch.set_num_threads(1)
from adapt.agent.runtime import Agent
from adapt.study.stages import adapted_model, agent_config, plan_world
from adapt.agent.sources import spec_source
from detector.checkpoint import load_models
from detector.evaluate import evaluate, paired_gain
from scenarios.loso import get_plan

work = Path("/work/runs/demo-w2"); models = work / "models-without-night"
name = sys.argv[1]; kv = dict(a.split("=") for a in sys.argv[2:])
plan = get_plan("demo")
pch = {k: type(getattr(plan, k))(v) for k, v in kv.items() if hasattr(plan, k)}
plan = plan.with_(**pch)
cfg = agent_config(plan, "gt")
if "init_from" in kv:
    cfg.job = replace(cfg.job, init_from=kv["init_from"])
ds = plan_world(plan, work / "world")
adir = Path(f"/work/runs/exp/agent-{name}")
shutil.rmtree(adir, ignore_errors=True)
t = time.time()
agent = Agent(models, adir, cfg, adapt="inline", device="cpu", log=lambda l: None)
try:
    summary = agent.run(spec_source(plan.drive("night")))
finally:
    agent.close()
test = ds.indices({"night"}, "test")
before = evaluate(load_models(models, "cpu"), ds, ["agnostic"], indices=test, min_confidence=cfg.min_confidence)
after = evaluate(adapted_model(models, adir, "cpu"), ds, ["adaptive"], indices=test, min_confidence=cfg.min_confidence)
g = paired_gain(after, "adaptive", before, "agnostic", "all")
job = summary["jobs"][-1] if summary["jobs"] else {}
print(json.dumps({"variant": name, "kv": kv, "before": before["map50"]["agnostic"]["all"],
                  "after": after["map50"]["adaptive"]["all"], "gain": g, "job": job.get("status"),
                  "routing": after["routing"]["adaptive"], "seconds": round(time.time() - t, 1),
                  "metrics": {k: job.get("metrics", {}).get(k) for k in ("init_from", "train_frames", "held_frames", "epochs", "gate")}}))
