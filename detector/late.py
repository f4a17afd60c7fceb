"""Training-free late fusion of the two single-modal detectors' outputs (the `late` mode).

Probabilistic ensembling as ProbEn does it (Chen et al., ECCV 2022): boxes of one class from
both modalities that overlap are one object; their scores are combined by Bayes' rule under
conditional independence of the modalities given the object, p(o | r, x) proportional to
p(o | r) p(o | x) / p(o), and the fused box is the score-weighted mean of the cluster's boxes.
A box seen by one modality only keeps its score (a missed detection is no evidence: each
detector's low scores are cut before NMS). No weights are learnt, so it is the baseline every
trained fusion set must beat, and a teacher for pseudo-labels that is none of the rivals a
job's gate judges.
"""
from __future__ import annotations

import numpy as np
import torch
from torchvision.ops import box_iou

from detector.model import Detections

IOU = 0.55  # ProbEn's cluster overlap
PRIOR = 0.5  # p(o): with 0.5 the rule multiplies the two odds


def bayes_fuse(scores: np.ndarray, prior: float = PRIOR) -> float:
    """Fused probability of independent per-modality scores: odds = prod(odds_i) / odds(prior)^(n-1)."""
    s = np.clip(np.asarray(scores, np.float64), 1e-6, 1 - 1e-6)
    log_odds = np.log(s / (1 - s)).sum() - (len(s) - 1) * np.log(prior / (1 - prior))
    return float(1.0 / (1.0 + np.exp(-log_odds)))


def late_fusion(a: Detections, b: Detections, iou: float = IOU, prior: float = PRIOR,
                max_det: int | None = None) -> Detections:
    """Fuse one frame's detections of two modalities (see the module docstring)."""
    boxes = np.concatenate([a.boxes, b.boxes]).astype(np.float32).reshape(-1, 4)
    scores = np.concatenate([a.scores, b.scores]).astype(np.float32)
    classes = np.concatenate([a.classes, b.classes]).astype(np.int64)
    source = np.concatenate([np.zeros(len(a), np.int64), np.ones(len(b), np.int64)])
    if not len(scores):
        return Detections(boxes, scores, classes)
    overlap = box_iou(torch.from_numpy(boxes), torch.from_numpy(boxes)).numpy()
    order = np.argsort(-scores, kind="stable")
    free = np.ones(len(scores), bool)
    out_b, out_s, out_c = [], [], []
    for i in order:
        if not free[i]:
            continue
        # the box itself always belongs: a zero-area box has no IoU (0/0) even with itself
        cluster = np.flatnonzero(free & (classes == classes[i]) & ((overlap[i] >= iou) | (np.arange(len(scores)) == i)))
        free[cluster] = False
        # one score per modality: its best box in the cluster (its own NMS already ran)
        best = [scores[cluster[source[cluster] == m]].max() for m in (0, 1) if (source[cluster] == m).any()]
        w = scores[cluster][:, None]
        out_b.append((boxes[cluster] * w).sum(0) / w.sum())
        out_s.append(bayes_fuse(best, prior) if len(best) > 1 else float(best[0]))
        out_c.append(classes[i])
    keep = np.argsort(-np.asarray(out_s), kind="stable")[:max_det]
    return Detections(np.asarray(out_b, np.float32)[keep].reshape(-1, 4), np.asarray(out_s, np.float32)[keep],
                      np.asarray(out_c, np.int64)[keep])
