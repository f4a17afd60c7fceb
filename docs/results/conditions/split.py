"""Does the agent's condition split cut one scene's buffer? For each shipped deploy stack: the
2400-frame exposure's 600-frame buffer of its hidden scene (16 drives; the learning curve's job
row buffers the same frames, adapt/study/exposure.buffered_samples), the agent's pooled features
of each frame, and `find_conditions` as the agent called it before (pooled features, no run
check) and as it calls it now (`Agent._enqueue`: the monitor's whitened space, runs per drive,
transient pieces merged). A two-condition check for each stack: 300 frames of one known scene's
buffer, then 300 of another's, which must split in two (purity: frames in a piece whose majority
scene is theirs).

    OMP_NUM_THREADS=1 python docs/results/conditions/split.py > docs/results/conditions/split.json
"""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from adapt.agent.conditions import find_conditions
from adapt.agent.runtime import Agent
from adapt.study.exposure import DRIVE_FRAMES, buffered_samples
from adapt.study.stages import agent_config
from adapt.zoo import stack_dir
from scenarios.loso import get_plan

SCENES = ("day", "night", "overcast", "fog", "snow")
CACHE = Path(tempfile.gettempdir()) / "rgbx-split-features"  # features of a buffer: rendering is the slow part


def features(agent, plan, hidden: str, scene: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pooled features, times, drive) of the scene's 2400-frame exposure buffer, by ``hidden``'s stack."""
    cached = CACHE / f"{hidden}-{scene}.npz"
    if not cached.exists():
        samples, _ = buffered_samples(plan, scene, 2400, 600)
        with torch.inference_mode():
            rows = [np.asarray(agent._infer(s)[1], dtype=np.float32).ravel() for _, s in samples]
        np.savez(cached, np.stack(rows), np.asarray([s.time for _, s in samples]))
    z = np.load(cached)
    t = z["arr_1"]
    return z["arr_0"], t, (t // (DRIVE_FRAMES / plan.drive_fps)).astype(int)  # drive k starts at k drives' time


def describe(split, truth=None) -> dict:
    out = {"conditions": split.n_conditions, "sizes": np.bincount(split.labels).tolist(), "reason": split.reason}
    if truth is not None:
        out["purity"] = round(sum(max(int((truth[split.labels == k] == v).sum()) for v in (0, 1))
                                  for k in range(split.n_conditions)) / len(truth), 3)
    return out


def main() -> None:
    plan = get_plan("demo")
    CACHE.mkdir(exist_ok=True)
    out = {"command": "python docs/results/conditions/split.py", "buffer": "2400-frame exposure, 600 frames, 16 drives"}
    for hidden in SCENES:
        with tempfile.TemporaryDirectory() as tmp, \
                Agent(stack_dir(f"demo-deploy-{hidden}"), Path(tmp) / "a", agent_config(plan, "gt"),
                      adapt="off", device="cpu", log=lambda m: None) as agent:
            cfg = agent.config
            kw = {"max_clusters": cfg.max_clusters, "min_size": cfg.min_frames, "seed": cfg.job.seed}
            a, b = [s for s in SCENES if s != hidden][:2]
            (fh, th, dh), (fa, ta, da), (fb, tb, db) = (features(agent, plan, hidden, s) for s in (hidden, a, b))
            # A then B on one stream (the harder case for the run check: one boundary, no drive to tell them)
            mix = (np.r_[fa[:300], fb[:300]], np.r_[ta[:300], tb[:300] + ta[299] + 1.0], np.zeros(600, int))
            truth = np.r_[np.zeros(300), np.ones(300)]
            row = {}
            for name, (f, t, d), tr in ((f"hidden {hidden}", (fh, th, dh), None), (f"{a} then {b}", mix, truth)):
                row[name] = {
                    "before": describe(find_conditions(f, t, min_run=0.0, **kw), tr),
                    "now": describe(find_conditions(agent.monitor.embed(f), t, streams=d, normalize=False, **kw), tr)}
            out[f"demo-deploy-{hidden}"] = row
            print(hidden, json.dumps(row), file=sys.stderr, flush=True)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
