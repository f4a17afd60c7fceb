"""Is the snow set better on the drive frames AFTER its job (never trained or gated on)? Scores
the detections each arm logged on the same late snow frames (gt arm: new-1 once the job landed;
pseudo arm: its job was rejected, so the thermal path for unknown frames or the routed set).

    python docs/results/loso-deploy-snow/after_job.py REPORT3
"""
import json
import sys
from collections import Counter
from pathlib import Path

from adapt.study.drive_eval import drive_map50
from memory.store import Store

root = Path(sys.argv[1]) / "snow"
trace = json.loads((root / "arm-gt" / "drive.json").read_text())["trace"]
classes = json.loads((root / "baseline" / "model.json").read_text())["config"]["class_names"]
first_new = next(i for i, s in zip(trace["index"], trace["set"]) if s == "new-1")
for arm in ("gt", "pseudo"):
    with Store.open(root / f"arm-{arm}" / "agent", create=False, readonly=True) as store:
        frames = [f for f in store.frames() if f.true_scene == "snow" and f.frame_index >= first_new]
        res = drive_map50(frames, classes, seed=0)
    print(arm, f"snow frames from {first_new}:", res["snow"], dict(Counter(f.chosen_set for f in frames)))
