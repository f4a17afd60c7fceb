"""The agent's own per-frame work on ONNX Runtime: one 200-frame agent pass (as `rgbx agent-bench
--runtime onnx` drives it) minus the time inside the calls the bare path makes too (`inputs`,
ONNX `frame` and `fused_outputs`, `decode`, `route`). One process, so both halves see the same
load, unlike agent-bench's two passes. Prints one JSON line; run the old and the new tree
alternately (an old tree from `git archive COMMIT | tar -x -C OLD`):

    OMP_NUM_THREADS=1 PYTHONPATH=TREE python docs/results/onnx/agent_split.py LABEL [--clock wall|cpu] >> LOG

Each line also gives the median, 99th percentile and slowest of the timed frames' ``step``.

``--after N``: N frames of the same drive run first, untimed (N = 200 fills the day reservoir, so
every timed frame is a long drive's frame: its offer draws, and is seldom kept).
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from adapt.agent.runtime import Agent
from adapt.config import AgentConfig
from adapt.study.agent_bench import _frames

STACK = Path(__file__).resolve().parents[3] / "adapt" / "stacks" / "demo-deploy-night"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("label")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    ap.add_argument("--models", type=Path, default=STACK)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--after", type=int, default=0, help="untimed frames before the timed ones")
    a = ap.parse_args()
    torch.set_num_threads(1)
    clock = time.perf_counter if a.clock == "wall" else time.process_time
    tmp = Path(tempfile.mkdtemp())
    try:
        agent = Agent(a.models, tmp / "agent", AgentConfig(), adapt="off", device="cpu", runtime="onnx")
        m, onnx = agent.model, agent.onnx
        drive = _frames("day", a.after + a.frames, m.image_size, 0)
        before, samples = drive[:a.after], drive[a.after:]
        shared = [0.0]

        def timed(obj, name):  # the bare path's calls, timed where the agent makes them
            f = getattr(obj, name)

            def g(*args, **kw):
                t0 = clock()
                out = f(*args, **kw)
                shared[0] += clock() - t0
                return out
            setattr(obj, name, g)

        for obj, name in ((m, "inputs"), (onnx, "frame"), (onnx, "fused_outputs"), (m, "decode"), (m, "route")):
            timed(obj, name)
        agent.step(samples[0])
        agent._new_stream()
        for s in before:
            agent.step(s)
        shared[0] = 0.0
        steps = []
        t0 = clock()
        for s in samples:
            t1 = clock()
            agent.step(s)
            steps.append(clock() - t1)
        loop = clock() - t0
        agent.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = len(samples)
    print(json.dumps({"code": a.label, "clock": a.clock, "after": a.after, "frames": n, "agent_ms": round(1000 * loop / n, 3),
                      "shared_ms": round(1000 * shared[0] / n, 3), "agent_only_ms": round(1000 * (loop - shared[0]) / n, 3),
                      "agent_only_fraction": round((loop - shared[0]) / shared[0], 3),
                      "step_ms_p50_p99_max": [round(1000 * float(np.percentile(steps, q)), 2) for q in (50, 99, 100)]}))


if __name__ == "__main__":
    main()
