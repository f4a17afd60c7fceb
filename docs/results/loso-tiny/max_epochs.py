"""The tiny LOSO study of tests/test_loso.py (night and day, paper protocol, gt labels) with the
plan's detector epochs changed: do better-trained tiny detectors let day gain?

    OMP_NUM_THREADS=1 python docs/results/loso-tiny/max_epochs.py 20 OUT
"""
import sys
import time

import torch

from adapt.study.loso import run_loso
from scenarios.loso import get_plan

torch.set_num_threads(1)
epochs, out = int(sys.argv[1]), sys.argv[2]
t = time.perf_counter()
res = run_loso(get_plan("tiny").with_(max_epochs=epochs), ["night", "day"], ["gt"], out, protocol="paper",
               device="cpu")
print("seconds", round(time.perf_counter() - t), res["seconds"])
for h in ("night", "day"):
    r = res["runs"][h]
    a = r["arms"]["gt"]
    print(h, "hidden", r["map50_hidden"], "candidates", a["candidates_hidden"], a["candidates_known"],
          "routed", a["routing_hidden_to_new"], "paired", a["paired"]["hidden_vs_baseline_agnostic"],
          "cls", a["old_scene_cls_acc"])
