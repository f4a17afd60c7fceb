"""What a score floor on the logged boxes would cost the drive's mAP@0.5: one agent drive (day,
night, fog) on the shipped night-deploy stack, then `drive_map50` of its logged detections as
they are and with the boxes under each floor dropped. Prints one JSON line:

    OMP_NUM_THREADS=1 python docs/results/onnx/log_floor.py > LOG
"""
from __future__ import annotations

import copy
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from adapt.agent.runtime import Agent
from adapt.config import AgentConfig
from adapt.study.drive_eval import drive_map50
from scenarios.drive import drive_from_segments, iter_drive

STACK = Path(__file__).resolve().parents[3] / "adapt" / "stacks" / "demo-deploy-night"
FLOORS = (0.01, 0.02, 0.05, 0.1)


def floored(frames, floor: float):
    out = []
    for f in frames:
        g, d = copy.copy(f), f.detections
        keep = [i for i, v in enumerate(d["scores"]) if v >= floor]
        g.detections = {k: [d[k][i] for i in keep] for k in d}
        out.append(g)
    return out


def main() -> None:
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp())
    try:
        with Agent(STACK, tmp / "agent", AgentConfig(), adapt="off", device="cpu", runtime="onnx") as agent:
            m = agent.model
            for s in iter_drive(drive_from_segments("floor", [("day", 150), ("night", 150), ("fog", 100)], seed=3,
                                                    size=m.image_size)):
                agent.step(s)
            frames, names = agent.store.frames(), list(m.class_names)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = drive_map50(frames, names, n_boot=0)
    res = {"frames": len(frames), "boxes_per_frame": float(np.mean([len(f.detections["scores"]) for f in frames])),
           "at_or_over": {str(t): round(float(np.mean([sum(v >= t for v in f.detections["scores"]) for f in frames])), 1)
                          for t in FLOORS},
           "map50": {k: round(v["map50"], 5) for k, v in base.items()}, "map50_with_floor": {}}
    for t in FLOORS:
        r = drive_map50(floored(frames, t), names, n_boot=0)
        res["map50_with_floor"][str(t)] = {k: round(v["map50"], 5) for k, v in r.items()}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
