"""The learning curve as the study ran it before `rgbx loso --exposure` existed: the same code
(adapt/study/exposure.py, moved there unchanged but for the bn variants and the rgb column), called on
a scratch folder with a zoo stack named directly. The figures in exposure.md came from this
command; `rgbx loso --plan demo --protocol deploy --hide SCENE --exposure ...` is the product's.

    python docs/results/exposure/curve.py WORK [--stack demo-deploy-night] [--exposure 150,600]
                                          [--variants all|a,b,...] [--buffer 600] [--out FILE.json]
                                          [--split test|val]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from adapt import zoo
from adapt.envinfo import environment
from adapt.study.stages import plan_world
from adapt.study.exposure import VARIANTS, learning_curve
from detector.checkpoint import load_models


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--stack", default="demo-deploy-night")
    ap.add_argument("--exposure", default="150,600")
    ap.add_argument("--variants", default="all")
    ap.add_argument("--buffer", type=int, default=600)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--split", default="test", choices=["test", "val"], help="stills scored (val: for choosing)")
    ap.add_argument("--epochs", type=int, help="cap every variant's epochs (a quick smoke run)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    variants = list(VARIANTS if a.variants == "all" else a.variants.split(","))
    plan, scene = zoo.parse_name(a.stack)
    a.work.mkdir(parents=True, exist_ok=True)
    world = plan_world(plan, a.work / "world")
    base = load_models(zoo.materialize(a.stack, a.work / "stack"), "cpu")  # a shipped stack, checked
    log = lambda line: print(line, flush=True)  # noqa: E731
    res = learning_curve(base, world, plan, scene, [int(x) for x in a.exposure.split(",")], variants, a.buffer,
                         a.split, a.epochs, log)
    if a.out:
        a.out.write_text(json.dumps({"stack": a.stack, **res, "env": environment()}, indent=1))


if __name__ == "__main__":
    main()
