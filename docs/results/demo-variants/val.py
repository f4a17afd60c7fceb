import json, sys
from pathlib import Path
import torch
torch.set_num_threads(1)
from adapt.study.stages import adapted_model, plan_world
from detector.checkpoint import load_models
from detector.evaluate import evaluate, paired_gain
from scenarios.loso import get_plan
work = Path("/work/runs/demo-w2"); models = work / "models-without-night"
ds = plan_world(get_plan("demo"), work / "world")
val = ds.indices({"night"}, "val")
before = evaluate(load_models(models, "cpu"), ds, ["agnostic"], indices=val, min_confidence=0.8)
for name in sys.argv[1:]:
    after = evaluate(adapted_model(models, Path(f"/work/runs/exp/agent-{name}"), "cpu"), ds, ["adaptive"], indices=val, min_confidence=0.8)
    g = paired_gain(after, "adaptive", before, "agnostic", "all")
    print(json.dumps({"variant": name, "val_before": before["map50"]["agnostic"]["all"], "val_after": after["map50"]["adaptive"]["all"], "gain": g}))
