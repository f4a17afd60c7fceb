"""How much does RGB know that thermal does not, per scene? Box-level union of the two
single-modal detectors (class-wise NMS over both detection lists at IoU 0.5) against each alone:
if the union does not beat thermal in a scene, the RGB branch carries little there that any fusion
of the two could add. Validation split only (the variants' choice reads validation too).

    python docs/results/night-fusion/late_union.py MODELS WORLD [SPLIT]
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from torchvision.ops import batched_nms, box_iou

from detector.checkpoint import load_models
from detector.coco import ImageDetections, score_prepared
from detector.data import prepare
from detector.evaluate import run_modes
from scenarios.readers import open_dataset

torch.set_num_threads(1)
if len(sys.argv) not in (3, 4):
    sys.exit(__doc__.split("\n\n")[1])
models, world_dir = Path(sys.argv[1]), Path(sys.argv[2])
split = sys.argv[3] if len(sys.argv) == 4 else "val"
for p in (models / "model.json", world_dir):
    if not p.exists():
        sys.exit(f"{p}: missing")
model = load_models(models, "cpu")
world = open_dataset(world_dir, classes=list(model.class_names))


def union(a, b, iou: float = 0.5) -> ImageDetections:
    boxes = np.concatenate([a.boxes, b.boxes]).astype(np.float32)
    scores = np.concatenate([a.scores, b.scores]).astype(np.float32)
    classes = np.concatenate([a.classes, b.classes]).astype(np.int64)
    if not len(boxes):
        return ImageDetections.empty()
    keep = batched_nms(torch.from_numpy(boxes), torch.from_numpy(scores), torch.from_numpy(classes), iou).numpy()
    return ImageDetections(boxes[keep], scores[keep], classes[keep])


def found(dets: ImageDetections, box: np.ndarray, cls: int, thr: float) -> bool:
    """A same-class detection at score >= thr overlapping the box at IoU >= 0.5."""
    m = (dets.classes == cls) & (dets.scores >= thr)
    if not m.any():
        return False
    iou = box_iou(torch.from_numpy(dets.boxes[m].astype(np.float32)), torch.from_numpy(box[None].astype(np.float32)))
    return bool((iou >= 0.5).any())


THR = 0.3
print(f"{split} split, mAP@0.5 (per class: person / car / bicycle); ground-truth boxes found at score >= {THR}, "
      "IoU >= 0.5: by both / RGB only / X only / neither")
print("| scene | rgb | x | x-adapter | agnostic | union rgb+x (NMS 0.5) | union - x | boxes: both / RGB only / X only / neither |")
print("|---|---|---|---|---|---|---|---|")
for scene in world.scenes:
    ps = prepare(world, world.indices(scenes={scene}, split=split), model.image_size)
    d = run_modes(model, ps, ["rgb", "x", "x-adapter", "agnostic"])["detections"]
    d["union"] = [union(a, b) for a, b in zip(d["rgb"], d["x"])]
    st = {m: score_prepared(ps, dets).stats() for m, dets in d.items()}
    count = np.zeros(4, int)  # both, rgb only, x only, neither
    for i in range(len(ps)):
        boxes, labels = ps.gt_original(i)
        for box, c in zip(boxes, labels):
            r, x = found(d["rgb"][i], box, int(c), THR), found(d["x"][i], box, int(c), THR)
            count[0 if r and x else 1 if r else 2 if x else 3] += 1
    cell = {m: f"{s['map50']:.3f} ({' / '.join(f'{v:.2f}' for v in s['ap50_per_class'].values())})" for m, s in st.items()}
    print(f"| {scene} | {cell['rgb']} | {cell['x']} | {cell['x-adapter']} | {cell['agnostic']} | {cell['union']} | "
          f"{st['union']['map50'] - st['x']['map50']:+.3f} | {' / '.join(map(str, count))} |", flush=True)
