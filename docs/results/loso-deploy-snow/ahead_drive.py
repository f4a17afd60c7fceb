"""Run one hidden scene's baseline-only stages of `rgbx loso` ahead of the oracle (same functions,
same cache keys), so they use a free core while the oracle trains."""
import sys
from pathlib import Path
import torch
torch.set_num_threads(1)
from adapt.study import loso as L
from adapt.study.stages import agent_config, cached_json, plan_world
from detector.checkpoint import file_sha256, load_models
from detector.evaluate import evaluate
from detector.model import resolve_device
from adapt.novelty.base_fit import monitor_evidence
from scenarios.loso import get_plan

plan = L.resolve_protocol(get_plan(sys.argv[1]), "deploy")
out, hidden, arms = Path(sys.argv[2]), sys.argv[3], sys.argv[4].split(",")
log = lambda s: print(s, flush=True)
ds = plan_world(plan, out / "world")
hdir = out / hidden
models = hdir / "baseline"
test = ds.indices(split="test")
cfg = agent_config(plan, arms[0])
cached_json(hdir / "eval_baseline.json", lambda: L._slim(evaluate(load_models(models, resolve_device("cpu")), ds, L.BASE_MODES,
            indices=test, min_confidence=cfg.min_confidence, seed=plan.seed)))
log("eval_baseline done")
cached_json(hdir / "novelty.json", lambda: monitor_evidence(load_models(models, resolve_device("cpu")), ds, novel=[hidden],
            split="test", seed=plan.seed))
log("novelty done")
for arm in arms:
    adir = hdir / f"arm-{arm}"
    key = {"monitor_sha256": file_sha256(models / "monitor.json"), "drive": plan.drive(hidden).to_dict(),
           "agent": agent_config(plan, arm).to_dict()}
    L.cached_for(adir / "drive.json", key, lambda: L.drive_arm(plan, hidden, models, adir / "agent", arm, "cpu", log))
    log(f"{arm} drive done")
    L.cached_for(adir / "on_road.json", key, lambda: {"map50": L._on_road(adir / "agent", ds, plan.seed)})
    log(f"{arm} on_road done")
