"""Would stronger tiny detectors make the tiny LOSO's mAP checks meaningful? (loso-tiny.md, "Recipe")

    python docs/results/loso-tiny/recipe.py LR DET_EPOCHS CAP CONV_INIT OUT [PROTOCOL [HIDE]]

runs the test suite's study (`tiny` plan, paper protocol, night and day hidden, gt labels; or
PROTOCOL ``deploy`` and the comma-separated hidden scenes HIDE) with
the tiny preset's detector learning rate and epochs, the plan's epoch cap (``none``: the preset's
own epochs, detectors DET_EPOCHS and fusion sets 10) and the fusion sets' conv init patched in
this process, and prints what the tests assert. The repo's recipe is ``2e-3 15 8 default``.
"""
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

from adapt.study.loso import run_loso
from detector import config as C
from scenarios.loso import get_plan

torch.set_num_threads(1)
if len(sys.argv) not in (6, 7, 8):
    sys.exit("usage: python docs/results/loso-tiny/recipe.py LR DET_EPOCHS CAP CONV_INIT OUT [PROTOCOL [HIDE]]")
lr, det_epochs, cap, conv_init, out = sys.argv[1:6]
protocol = sys.argv[6] if len(sys.argv) > 6 else "paper"
hide = sys.argv[7].split(",") if len(sys.argv) > 7 else ["night", "day"]
tiny = C.PRESETS["tiny"]
C.PRESETS["tiny"] = replace(tiny, train=replace(tiny.train, lr=float(lr), max_epochs=int(det_epochs)),
                            fusion=replace(tiny.fusion, conv_init=conv_init))
plan = get_plan("tiny").with_(max_epochs=None if cap == "none" else int(cap))
res = run_loso(plan, hide, ["gt"], Path(out), protocol=protocol, device="cpu")
val = {m: json.loads((Path(out) / "oracle" / "stages" / f"{m}.json").read_text())["best_map50"] for m in ("rgb", "x")}
print("detector validation mAP@0.5", {m: round(v, 3) for m, v in val.items()})
for h in hide:
    r = res["runs"][h]
    a = r["arms"]["gt"]
    m = r["map50_hidden"]
    print(h, json.dumps({"candidates_hidden": a["candidates_hidden"], "candidates_known": a["candidates_known"],
                         "jobs": [j["status"] for j in a["jobs"]], "routed_to_new": a["routing_hidden_to_new"],
                         "map50_hidden": {k: m[k] for k in ("x", "x-adapter", "agnostic", "after")},
                         "paired_gain": a["paired"]["hidden_vs_baseline_agnostic"],
                         "old_cls": [r["old_scene_cls_acc"]["before"], r["old_scene_cls_acc"]["after"]]}))
