"""Run a finished job's gate again on its own held-out frames under another gate rule, with the
job's own code (adapt.job.run.AdaptationJob.step_gate) on a copy of its folder; the agent's folder is
only read. Prints the verdict and the paired intervals of gate.json. For a job that ran first on
its models (no earlier bank entries), as in every LOSO arm's job 1.

    python docs/results/gate/regate.py MODELS AGENT JOB [LEVEL|none ...]
"""
import json
import re
import shutil
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

import torch

from adapt.config import JobConfig
from adapt.job.run import AdaptationJob, JobRejected
from detector.checkpoint import load_models
from memory.store import Store

torch.set_num_threads(1)
LEVEL = re.compile(r"^(none|0?\.\d+)$")
if len(sys.argv) < 4 or not sys.argv[3].isdigit() or not all(LEVEL.match(a) for a in sys.argv[4:]):
    sys.exit("usage: python docs/results/gate/regate.py MODELS AGENT JOB [LEVEL|none ...]  (LEVEL in (0, 1))")
models_dir, agent, job_id = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
levels = [None if a == "none" else float(a) for a in sys.argv[4:]] or [None, 0.95]
for need in (models_dir / "model.json", agent / "store.db"):
    if not need.exists():
        sys.exit(f"{need}: missing (MODELS: a models directory; AGENT: an agent folder)")
with Store.open(agent, create=False, readonly=True) as store, tempfile.TemporaryDirectory() as tmp:
    job = store.jobs.get(job_id)
    if any(e.job_id is not None and e.job_id < job_id for e in store.bank.list()):
        sys.exit(f"job {job_id}: earlier jobs changed the bank; this script re-gates first jobs only")
    model = load_models(models_dir, "cpu")  # the gate only reads it; the first step_train adds the set
    for level in levels:
        runner = AdaptationJob(store, job, "regate", model, models_dir)
        runner.dir = Path(tmp) / f"job{job_id}-{level}"
        shutil.copytree(agent / "jobs" / str(job_id), runner.dir, ignore=shutil.ignore_patterns("gate.json"))
        runner.log = print
        runner.cfg = JobConfig(**{**asdict(runner.cfg), "gate_level": level})
        runner.step_train()  # finds train.json: loads the trained set into the model
        try:
            runner.step_gate()
        except JobRejected:
            pass
        g = json.loads((runner.dir / "gate.json").read_text())
        print(json.dumps({"job": job_id, "level": level, "accepted": g["accepted"], "adopted": g["adopted"],
                          "map50": {k: g[k] for k in ("map50_new", "map50_fallback", "map50_unknown_set",
                                                      "map50_current")},
                          "ci_new": g.get("ci_new"), "ci_unknown_set": g.get("ci_unknown_set")}), flush=True)
