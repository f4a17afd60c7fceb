"""Where an adaptation job's boxes come from: ground truth, imported annotations, or
pseudo-labels from the detector that was driving (the fallback set), kept when confident and,
optionally, when a box of the same class overlaps it in a neighbouring frame (a cheap tracker:
one-frame false positives rarely persist)."""
from __future__ import annotations

import numpy as np
from torchvision.ops import box_iou
import torch

from memory.frames import Frame


def _arr(d: dict | None, key: str, shape: tuple, dtype) -> np.ndarray:
    if not d or key not in d or d[key] is None:
        return np.zeros(shape, dtype)
    return np.asarray(d[key], dtype).reshape(shape)


def ground_truth(f: Frame, field: str = "labels") -> tuple[np.ndarray, np.ndarray] | None:
    """(boxes xyxy, labels) the stream carried (field "labels") or imported ("annotations")."""
    d = getattr(f, field)
    if d is None:
        return None
    return _arr(d, "boxes", (-1, 4), np.float32), _arr(d, "labels", (-1,), np.int64)


def confident(f: Frame, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    boxes = _arr(f.detections, "boxes", (-1, 4), np.float32)
    scores = _arr(f.detections, "scores", (-1,), np.float32)
    classes = _arr(f.detections, "classes", (-1,), np.int64)
    keep = scores >= threshold
    return boxes[keep], classes[keep]


def _neighbours(frames: list[Frame], k: int, gap: int = 2) -> list[int]:
    """Indices of frames of the same drive within ``gap`` frame indices of frame k."""
    f = frames[k]
    out = []
    for j in (k - 1, k + 1):
        if 0 <= j < len(frames):
            g = frames[j]
            if g.drive == f.drive and f.frame_index is not None and g.frame_index is not None \
                    and abs(g.frame_index - f.frame_index) <= gap:
                out.append(j)
    return out


def pseudo_labels(frames: list[Frame], threshold: float, stable: bool = True, iou: float = 0.5
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame (time order): confident detections, filtered for temporal stability.

    A frame with no neighbour to check against keeps its confident boxes as they are."""
    conf = [confident(f, threshold) for f in frames]
    if not stable:
        return conf
    out = []
    for k, (boxes, classes) in enumerate(conf):
        near = _neighbours(frames, k)
        if not near or not len(boxes):
            out.append((boxes, classes))
            continue
        keep = np.zeros(len(boxes), bool)
        for j in near:
            nb, nc = conf[j]
            if not len(nb):
                continue
            m = box_iou(torch.from_numpy(boxes), torch.from_numpy(nb)).numpy()
            keep |= ((m >= iou) & (classes[:, None] == nc[None, :])).any(1)
        out.append((boxes[keep], classes[keep]))
    return out


QUALITY_THRESHOLDS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


def match_counts(pred: tuple[np.ndarray, np.ndarray], gt: tuple[np.ndarray, np.ndarray],
                 iou: float = 0.5) -> tuple[int, int, int]:
    """(true positives, false positives, misses) of one frame's boxes against its ground truth:
    greedy one-to-one matching by IoU within a class (the COCO rule at one IoU)."""
    (pb, pc), (gb, gc) = pred, gt
    if not len(pb) or not len(gb):
        return 0, len(pb), len(gb)
    m = box_iou(torch.from_numpy(np.asarray(pb, np.float32)), torch.from_numpy(np.asarray(gb, np.float32))).numpy()
    m[np.asarray(pc)[:, None] != np.asarray(gc)[None, :]] = 0.0
    used_p, used_g = set(), set()
    for i, j in sorted(zip(*np.nonzero(m >= iou)), key=lambda ij: -m[ij]):
        if i not in used_p and j not in used_g:
            used_p.add(i)
            used_g.add(j)
    tp = len(used_p)
    return tp, len(pb) - tp, len(gb) - tp


def pseudo_quality(frames: list[Frame], stable: bool = True, iou: float = 0.5,
                   thresholds=QUALITY_THRESHOLDS) -> dict | None:
    """Precision and recall of the pseudo-labels at several score thresholds against the
    stream's own ground truth (None when the frames carry none): the evidence for the
    threshold default, measured on the very frames a job would train on."""
    have = [k for k, f in enumerate(frames) if f.labels is not None]
    if not have:
        return None
    gts = [ground_truth(frames[k]) for k in have]
    out = {}
    for t in thresholds:
        got = pseudo_labels(frames, t, stable, iou)
        tp = fp = fn = 0
        for k, g in zip(have, gts):
            a, b, c = match_counts(got[k], g, iou)
            tp, fp, fn = tp + a, fp + b, fn + c
        out[f"{t:g}"] = {"precision": tp / (tp + fp) if tp + fp else None,
                         "recall": tp / (tp + fn) if tp + fn else None, "boxes": tp + fp}
    return out
