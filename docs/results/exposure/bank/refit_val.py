"""Does the job's refit cost at a large buffer? The `job` row on the hidden scene's VAL stills with
the demo plan's job as shipped (refit on) and with ``refit`` off, everything else the same.

    OMP_NUM_THREADS=1 python docs/results/exposure/bank/refit_val.py SCENE on|off W [--exposure 2400]

Writes W/exposure-SCENE.json and W/table-SCENE.md as `rgbx loso --exposure ... --variants job
--split val` does; run the two settings into two folders.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from adapt.study.exposure import run_exposure
from scenarios.loso import get_plan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("refit", choices=["on", "off"])
    ap.add_argument("work", type=Path)
    ap.add_argument("--exposure", type=int, default=2400)
    a = ap.parse_args()
    torch.set_num_threads(1)
    plan = get_plan("demo")
    plan = dataclasses.replace(plan, protocol="deploy", job={**plan.job, "refit": a.refit == "on"})
    run_exposure(plan, a.scene, a.work, [a.exposure], ["job"], split="val", log=lambda line: print(line, flush=True))


if __name__ == "__main__":
    main()
