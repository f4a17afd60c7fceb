"""Would stronger tiny detectors make the tiny LOSO's mAP checks meaningful? (loso-tiny.md, "Recipe")

    python docs/results/loso-tiny/recipe.py LR DET_EPOCHS CAP CONV_INIT OUT

runs the test suite's study (`tiny` plan, paper protocol, night and day hidden, gt labels) with
the tiny preset's detector learning rate and epochs, the plan's epoch cap (``none``: the preset's
own epochs, detectors DET_EPOCHS and fusion sets 10) and the fusion sets' conv init patched in
this process, and prints what the tests assert. The repo's recipe is ``2e-3 15 8 default``.
"""
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

from adapt.loso import run_loso
from detector import config as C
from scenarios.loso import get_plan

torch.set_num_threads(1)
lr, det_epochs, cap, conv_init, out = sys.argv[1:6]
tiny = C.PRESETS["tiny"]
C.PRESETS["tiny"] = replace(tiny, train=replace(tiny.train, lr=float(lr), max_epochs=int(det_epochs)),
                            fusion=replace(tiny.fusion, conv_init=conv_init))
plan = get_plan("tiny").with_(max_epochs=None if cap == "none" else int(cap))
res = run_loso(plan, ["night", "day"], ["gt"], Path(out), protocol="paper", device="cpu")
val = {m: json.loads((Path(out) / "oracle" / "stages" / f"{m}.json").read_text())["best_map50"] for m in ("rgb", "x")}
print("detector validation mAP@0.5", {m: round(v, 3) for m, v in val.items()})
for h in ("night", "day"):
    r = res["runs"][h]
    a = r["arms"]["gt"]
    m = r["map50_hidden"]
    print(h, json.dumps({"candidates_hidden": a["candidates_hidden"], "candidates_known": a["candidates_known"],
                         "jobs": [j["status"] for j in a["jobs"]], "routed_to_new": a["routing_hidden_to_new"],
                         "map50_hidden": {k: m[k] for k in ("x", "x-adapter", "agnostic", "after")},
                         "paired_gain": a["paired"]["hidden_vs_baseline_agnostic"],
                         "old_cls": [r["old_scene_cls_acc"]["before"], r["old_scene_cls_acc"]["after"]]}))
