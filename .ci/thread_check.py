"""Run the tiny LOSO study at 1 and at 2 threads and print which figures move.

Measured information for the CI log, not an assertion: a figure that moves with the thread
count (a different reduction order in the float kernels) cannot be asserted at its noise floor.
One hidden scene (night), not two: half the time, and the suite tests the rest.
Usage: python .ci/thread_check.py WORK_DIR   (exit 0 unless a study itself fails)
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
THREADS = (1, 2)
STUDY = ["loso", "--plan", "tiny", "--hide", "night", "--labels", "gt", "--protocol", "paper",
         "--device", "cpu", "--json"]


def leaves(obj, prefix=""):
    """(path, value) for every number and short string of a results object."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k not in ("seconds", "seconds_first_run", "env", "files", "adapt_seconds", "adapt_seconds_split"):
                yield from leaves(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, list) and len(obj) <= 64:
        for i, v in enumerate(obj):
            yield from leaves(v, f"{prefix}[{i}]")
    elif isinstance(obj, (int, float, str, bool)) or obj is None:
        yield prefix, obj


def main(work: Path) -> int:
    results, took = {}, {}
    for t in THREADS:
        env = {**os.environ, "OMP_NUM_THREADS": str(t), "MKL_NUM_THREADS": str(t), "OPENBLAS_NUM_THREADS": str(t)}
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "adapt", *STUDY, "--out", str(work / f"threads-{t}")],
                           capture_output=True, text=True, cwd=ROOT, env=env)
        took[t] = time.perf_counter() - t0
        if p.returncode != 0:
            print(f"thread check: the study at {t} thread(s) failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
            return p.returncode
        results[t] = json.loads(p.stdout)
    a, b = (dict(leaves(results[t]["runs"])) for t in THREADS)
    moved = [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    env = results[THREADS[0]]["env"]
    print(f"thread check on {env['cpu']} ({env['torch'].get('cpu_capability')}), tiny LOSO night, paper protocol: "
          + ", ".join(f"{t} thread(s) {took[t]:.0f} s" for t in THREADS))
    for t in THREADS:
        for h, r in results[t]["runs"].items():
            arm = r["arms"]["gt"]
            print(f"  {t} thread(s), {h} hidden: routing to new sets {arm['routing_hidden']} "
                  f"({r['routing_hidden_to_new']}), mAP@0.5 {r['map50_hidden']['agnostic']} -> {r['map50_hidden']['after']}, "
                  f"job {r['job_status']}, new sets {arm['new_sets']}")
    print(f"{len(moved)} of {len(set(a) | set(b))} figures differ between {THREADS[0]} and {THREADS[1]} threads")
    for k, x, y in moved[:200]:
        print(f"  {k}: {x} | {y}")
    if len(moved) > 200:
        print(f"  ... and {len(moved) - 200} more")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python .ci/thread_check.py WORK_DIR")
    sys.exit(main(Path(sys.argv[1])))
