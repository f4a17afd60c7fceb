"""Scene-classifier training on cached pooled RGB features (the backbone stays frozen).

Also the path after growth: the agent passes replay features of the old scenes plus the new
scene's features, so old rows keep being fitted while the new row learns.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from detector.config import TrainConfig
from detector.data import epoch_order
from detector.errors import ModelError
from detector.loop import Progress, fit
from detector.model import RGBXDetector
from detector.train_fusion import holdout_split


def scene_indices(model: RGBXDetector, scene_labels: Sequence) -> np.ndarray:
    """Scene names (or integer indices) -> indices into ``model.scenes``; unknown -> ModelError."""
    scenes = list(model.scenes)
    if not scenes:
        raise ModelError("the scene classifier knows no scenes (create the model with scenes, or grow it)")
    out = []
    for s in scene_labels:
        if isinstance(s, (int, np.integer)):
            if not 0 <= int(s) < len(scenes):
                raise ModelError(f"scene index {int(s)} outside the classifier's {len(scenes)} scenes")
            out.append(int(s))
        elif s in scenes:
            out.append(scenes.index(s))
        else:
            raise ModelError(f"unknown scene {s!r}; the classifier knows: {', '.join(scenes)}")
    return np.asarray(out, np.int64)


@torch.no_grad()
def classifier_top1(model: RGBXDetector, pooled: np.ndarray, targets: np.ndarray) -> float:
    """Top-1 accuracy of the classifier on pooled features."""
    if len(targets) == 0:
        return 0.0
    was = model.classifier.training
    model.classifier.eval()
    probs = model.classify(torch.as_tensor(np.asarray(pooled), dtype=torch.float32, device=model.device))
    model.classifier.train(was)
    return float((probs.argmax(1).cpu().numpy() == targets).mean())


def train_classifier(model: RGBXDetector, pooled, scene_labels: Sequence, cfg: TrainConfig | None = None,
                     val_pooled=None, val_labels: Sequence | None = None, val_fraction: float = 0.2,
                     progress: Progress | None = None) -> dict:
    """Fit the classifier on pooled features (N, D) and their scenes (names or indices).

    Validation (for early stopping on top-1): ``val_pooled``/``val_labels`` when given, else a
    seeded ``val_fraction`` held out per call. The classifier is left at its best epoch."""
    cfg = cfg or TrainConfig(lr=1e-2, max_epochs=60, patience=6, batch_size=64, warmup_steps=0)
    x = np.asarray(pooled, np.float32)
    y = scene_indices(model, scene_labels)
    if x.ndim != 2 or x.shape[0] != len(y) or x.shape[1] != model.pooled_dim:
        raise ModelError(f"pooled features {x.shape} do not fit {len(y)} labels x {model.pooled_dim} dims")
    if val_pooled is None:
        tr, va = holdout_split(len(y), val_fraction, cfg.seed)
        xv, yv, x, y = x[va], y[va], x[tr], y[tr]
    else:
        xv, yv = np.asarray(val_pooled, np.float32), scene_indices(model, val_labels)
    if len(y) == 0 or len(yv) == 0:
        raise ModelError("scene classifier: empty training or validation set")
    dev = model.device
    xt, yt = torch.from_numpy(x).to(dev), torch.from_numpy(y).to(dev)
    # balance scenes: a scene seen rarely (a new one, or an undersampled replay) still counts
    counts = np.bincount(y, minlength=len(model.scenes)).astype(np.float32)
    weight = torch.as_tensor(np.where(counts > 0, counts.sum() / np.maximum(counts, 1) / max(1, (counts > 0).sum()), 0.0),
                             dtype=torch.float32, device=dev)
    model.set_trainable("classifier")

    def step_loss(idx):
        idx = torch.as_tensor(idx, device=dev)
        return F.cross_entropy(model.classifier(xt[idx]), yt[idx], weight=weight)

    try:
        result = fit(module=model.classifier, params=model.classifier.parameters(), step_loss=step_loss,
                     epoch_batches=lambda e: epoch_order(len(y), cfg.batch_size, cfg.seed, e),
                     score=lambda: classifier_top1(model, xv, yv), cfg=cfg, progress=progress,
                     label="classifier", score_name="top1")
    finally:
        model.set_trainable("none")
    return result.as_dict() | {"train_top1": classifier_top1(model, x, y), "val_top1": classifier_top1(model, xv, yv),
                  "scenes": list(model.scenes), "train_items": int(len(y)), "val_items": int(len(yv))}
