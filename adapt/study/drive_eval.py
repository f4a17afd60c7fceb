"""mAP of what the agent detected WHILE driving, from its replay store.

Still-image evaluation routes test stills by the classifier alone; on the road the monitor's
unknown state, the set it chose and the bank at that moment decided each frame's detections, and
the store logged them with the stream's ground truth. This scores those logged detections, per
true scene, with the same pycocotools scorer and bootstrap as `detector.evaluate`.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from detector.coco import CocoScorer, ImageDetections, ground_truth_dict, results_list
from memory.frames import Frame


def _dets(f: Frame) -> ImageDetections:
    d = f.detections or {}
    return ImageDetections(np.asarray(d.get("boxes", []), np.float32).reshape(-1, 4),
                           np.asarray(d.get("scores", []), np.float32).reshape(-1),
                           np.asarray(d.get("classes", []), np.int64).reshape(-1))


def drive_scorer(frames: Sequence[Frame], class_names: Sequence[str]) -> tuple[CocoScorer | None, list[Frame]]:
    """A scorer over the frames that carry ground truth (a frame without labels is skipped), and
    those frames in scorer order. Two drives over the same stream give the same rows, so their
    bootstrap draws pair (``detector.coco.paired_interval``). Known frames are logged without
    images, so without a size: bbox AP does not read it, 0 stands in."""
    rows = [f for f in frames if f.labels is not None]
    if not rows:
        return None, []
    ids = list(range(1, len(rows) + 1))
    gts = [f.boxes_labels("labels") for f in rows]
    gt = ground_truth_dict(ids, [(f.width or 0, f.height or 0) for f in rows], [g[0] for g in gts], [g[1] for g in gts],
                           class_names)
    return CocoScorer(gt, results_list(ids, [_dets(f) for f in rows])), rows


def drive_map50(frames: Sequence[Frame], class_names: Sequence[str],
                group: Callable[[Frame], str | None] = lambda f: f.true_scene,
                n_boot: int = 200, seed: int = 0) -> dict[str, dict]:
    """{group: {"frames", "map50", "ci95"}} plus "all", over the frames that carry ground truth."""
    scorer, rows = drive_scorer(frames, class_names)
    if scorer is None:
        return {}
    groups: dict[str, list[int]] = {}
    for k, f in enumerate(rows):
        g = group(f)
        if g is not None:
            groups.setdefault(str(g), []).append(k)
    groups["all"] = list(range(len(rows)))
    out = {}
    for name, pos in groups.items():
        ci = scorer.bootstrap(pos, n=n_boot, seed=seed)
        out[name] = {"frames": len(pos), "map50": scorer.stats(pos)["map50"],
                     "ci95": None if ci is None else [round(ci[0], 4), round(ci[1], 4)]}
    return out
