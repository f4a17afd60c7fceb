"""Train one base stack of a LOSO study ahead of `rgbx loso` (same arguments as run_loso), so the
oracle and a baseline can train in two processes at once; `rgbx loso` then finds them cached."""
import sys
from pathlib import Path
import torch
torch.set_num_threads(1)
from adapt.study.stages import ensure_base, plan_world
from scenarios.loso import get_plan, LosoPlan
plan = get_plan(sys.argv[1]).with_(protocol="deploy")
out, which = Path(sys.argv[2]), sys.argv[3]
ds = plan_world(plan, out / "world")
if which == "oracle":
    ensure_base(ds, out / "oracle", plan.preset, score=plan.novelty_score, hysteresis=plan.hysteresis,
                max_epochs=plan.max_epochs, stage=lambda n, w: print(n, w, flush=True), device="cpu")
else:
    ensure_base(ds, out / which / "baseline", plan.preset, exclude=which, score=plan.novelty_score,
                hysteresis=plan.hysteresis, max_epochs=plan.max_epochs, stage=lambda n, w: print(n, w, flush=True),
                device="cpu")
print("done", which, flush=True)
