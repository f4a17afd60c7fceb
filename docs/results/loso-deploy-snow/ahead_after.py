"""The adapted agent's evaluation stage of `rgbx loso` for one hidden scene, ahead of the oracle
(same functions, same cache keys): python ahead_after.py PLAN OUT HIDDEN ARMS."""
import sys
from pathlib import Path
import torch
torch.set_num_threads(1)
from adapt.study import loso as L
from adapt.study.stages import agent_config, adapted_model, plan_world
from detector.checkpoint import file_sha256, load_models
from detector.evaluate import evaluate
from detector.model import resolve_device
from scenarios.loso import get_plan
import json
plan = L.resolve_protocol(get_plan(sys.argv[1]), "deploy")
out, hidden, arms = Path(sys.argv[2]), sys.argv[3], sys.argv[4].split(",")
ds = plan_world(plan, out / "world")
hdir = out / hidden
models = hdir / "baseline"
test = ds.indices(split="test")
known = plan.known(hidden)
cfg = agent_config(plan, arms[0])
base_sets = set(load_models(models, resolve_device("cpu")).sets)
for arm in arms:
    adir = hdir / f"arm-{arm}"
    key = {"monitor_sha256": file_sha256(models / "monitor.json"), "drive": plan.drive(hidden).to_dict(),
           "agent": agent_config(plan, arm).to_dict()}
    drive = json.loads((adir / "drive.json").read_text())
    new_sets = [s for s in drive["summary"]["bank"] if s not in base_sets]
    def after_eval() -> dict:
        model = adapted_model(models, adir / "agent", "cpu")
        ev = L._slim(evaluate(model, ds, ["adaptive"], indices=test, min_confidence=cfg.min_confidence, seed=plan.seed))
        pairs = [(s, s) for s in known if s in model.sets] + [(hidden, n) for n in new_sets]
        ev["attention"] = {name: {"scene": scene, "frames": len(ds.indices({scene}, "test")),
                                  "mean": L.mean_attention(model, ds, ds.indices({scene}, "test"), name)}
                           for scene, name in pairs}
        return ev
    L.cached_for(adir / "eval_after.json", key, after_eval)
    print(arm, "after done", flush=True)
