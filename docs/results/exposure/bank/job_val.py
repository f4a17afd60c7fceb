"""The `job` row with one of the demo plan's job settings changed, on the hidden scene's VAL or
test stills, to choose a job recipe on val before it meets the test stills.

    OMP_NUM_THREADS=1 python docs/results/exposure/bank/job_val.py SCENE W [--split val] [--job KEY=JSON ...]

e.g. `--job xnorm_patience=20`. Writes W/exposure-SCENE.json and W/table-SCENE.md as `rgbx loso
--plan demo --protocol deploy --exposure 2400 --variants job --split val` does (that command is
this script with no --job); each JSON's `plan_job` records the job settings used.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch

from adapt.study.exposure import run_exposure
from scenarios.loso import get_plan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("work", type=Path)
    ap.add_argument("--split", default="val", choices=["val", "test"])
    ap.add_argument("--exposure", type=int, default=2400)
    ap.add_argument("--job", action="append", default=[], metavar="KEY=JSON")
    a = ap.parse_args()
    torch.set_num_threads(1)
    plan = get_plan("demo")
    job = dict(plan.job)
    for kv in a.job:
        key, _, value = kv.partition("=")
        job[key] = json.loads(value)
    plan = dataclasses.replace(plan, protocol="deploy", job=job)
    print(f"job settings: {json.dumps(job)}", flush=True)
    run_exposure(plan, a.scene, a.work, [a.exposure], ["job"], split=a.split, log=lambda line: print(line, flush=True))
    out = a.work / f"exposure-{a.scene}.json"
    d = json.loads(out.read_text())
    d["plan_job"] = job
    out.write_text(json.dumps(d, indent=1))


if __name__ == "__main__":
    main()
