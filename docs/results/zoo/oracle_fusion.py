"""Fusion against each single modality and the `x-adapter` control on a shipped stack's test
stills, per scene and over all, with paired intervals (the detector's claim: fused at least the
best of those in each scene within noise, and above them over all scenes).

    OMP_NUM_THREADS=1 python docs/results/zoo/oracle_fusion.py [STACK] W > table.md

STACK: a zoo name (default demo-oracle, every scene seen); W: a work folder (the plan's world is
rendered there). Bootstrap over the test stills, seed 0, 200 resamples, the same for every mode.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from adapt import zoo
from adapt.study.stages import plan_world
from detector.checkpoint import load_models
from detector.evaluate import evaluate, format_gain, paired_gain

RIVALS = ("rgb", "x", "x-adapter")
FUSED = ("agnostic", "adaptive")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stack", nargs="?", default="demo-oracle")
    ap.add_argument("work", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(1)
    plan, _ = zoo.parse_name(a.stack)
    world = plan_world(plan, a.work / "world")
    model = load_models(zoo.materialize(a.stack, a.work / "stacks" / a.stack), "cpu").eval()
    ev = evaluate(model, world, modes=[*RIVALS, *FUSED], split="test")
    scenes = [*plan.scenes, "all"]
    counts = ", ".join(f"{s} {ev['images'][s]}" for s in plan.scenes)
    print(f"{a.stack}, test stills ({counts}): mAP@0.5, then fused "
          "minus the best rival of that scene (paired 95 % interval)\n")
    print("| scene | " + " | ".join(RIVALS + FUSED) + " | best rival | " + " | ".join(f"{f} - best rival" for f in FUSED) + " |")
    print("|---" * (len(RIVALS) + len(FUSED) + 2 + len(FUSED)) + "|")
    for s in scenes:
        vals = {m: ev["map50"][m][s] for m in (*RIVALS, *FUSED)}
        best = max(RIVALS, key=lambda m: vals[m])
        gains = [format_gain(paired_gain(ev, f, ev, best, s)) for f in FUSED]
        print(f"| {s} | " + " | ".join(f"{vals[m]:.3f}" for m in (*RIVALS, *FUSED)) + f" | {best} | " + " | ".join(gains) + " |")


if __name__ == "__main__":
    main()
