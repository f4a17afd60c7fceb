"""Samples -> model tensors: letterbox to the preset size, effdet targets, seeded batching, flips.

Images are letterboxed once (``PreparedSet``, uint8 in memory) because PNG decoding and resizing
would otherwise dominate short CPU epochs; batches are then cheap views into those arrays.
effdet's bench wants targets as ``bbox`` (B, M, 4) yxyx in input pixels, ``cls`` (B, M) with
classes 1..N and -1 padding, plus ``img_scale``/``img_size`` to map detections back to the
original image (detections come out xyxy in original pixels, classes 1..N).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np
import torch

from detector.errors import ModelError
from scenarios.sample import Sample

Progress = Callable[[int, int, str], None]

# Per-modality normalisation (mean, std) on [0, 1] pixel values: the one table both the model
# (detector/model.py normalises its [0, 1] inputs with it) and the letterbox padding use; padding
# with the mean makes the border zero after normalisation.
NORMALISATION: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "rgb": ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)),
    "x": ((0.5,), (0.25,)),
}
PAD_FILL: dict[str, tuple[float, ...]] = {k: mean for k, (mean, _) in NORMALISATION.items()}


def letterbox(img: np.ndarray, size: int, fill: Sequence[float]) -> tuple[np.ndarray, float]:
    """Resize the longer side to ``size`` keeping aspect, pad bottom/right to ``size`` x ``size``.

    Returns the canvas and the scale (input pixels per original pixel)."""
    h, w = img.shape[:2]
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(img, (nw, nh), interpolation=interp) if (nh, nw) != (h, w) else img
    shape = (size, size) + img.shape[2:]
    canvas = np.empty(shape, np.uint8)
    fill_u8 = np.asarray([round(f * 255) for f in fill], np.uint8)
    canvas[...] = fill_u8 if img.ndim == 3 else fill_u8[0]
    canvas[:nh, :nw] = resized
    return canvas, scale


@dataclass
class PreparedSet:
    """Letterboxed samples of one dataset (or subset), ready to batch.

    rgb (N, S, S, 3) and x (N, S, S) uint8; boxes[i] (M, 4) xyxy in INPUT pixels; labels[i]
    0-based; scale[i] input/original; orig_size[i] (w, h); image_ids as in the dataset (or
    index + 1 when the reader has none)."""

    size: int
    rgb: np.ndarray
    x: np.ndarray
    boxes: list[np.ndarray]
    labels: list[np.ndarray]
    scale: np.ndarray
    orig_size: np.ndarray
    image_ids: np.ndarray
    scenes: list[str | None]
    names: list[str]
    class_names: list[str]

    def __len__(self) -> int:
        return len(self.names)

    def gt_original(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of item i in ORIGINAL pixels (xyxy, 0-based labels), for COCO scoring."""
        return self.boxes[i] / self.scale[i], self.labels[i]

    def subset(self, idx: Sequence[int]) -> "PreparedSet":
        idx = list(idx)
        return PreparedSet(self.size, self.rgb[idx], self.x[idx], [self.boxes[i] for i in idx],
                           [self.labels[i] for i in idx], self.scale[idx], self.orig_size[idx],
                           self.image_ids[idx], [self.scenes[i] for i in idx],
                           [self.names[i] for i in idx], list(self.class_names))


def prepare_sample(s: Sample, size: int) -> dict:
    """One sample letterboxed, with its boxes in input pixels."""
    if s.x.ndim != 2 or s.rgb.shape[:2] != s.x.shape[:2]:
        raise ModelError(f"{s.name}: rgb {s.rgb.shape} and x {s.x.shape} do not pair")
    rgb, scale = letterbox(s.rgb, size, PAD_FILL["rgb"])
    x, _ = letterbox(s.x, size, PAD_FILL["x"])
    boxes = np.asarray(s.boxes, np.float32).reshape(-1, 4) * scale
    return {"rgb": rgb, "x": x, "boxes": boxes, "labels": np.asarray(s.labels, np.int64).reshape(-1),
            "scale": scale, "orig_size": (s.size[1], s.size[0]), "scene": s.scene, "name": s.name,
            "image_id": s.image_id}


def _check_labels(name: str, labels: np.ndarray, class_names: Sequence[str]) -> None:
    if len(labels) and (labels.min() < 0 or labels.max() >= len(class_names)):
        raise ModelError(f"{name}: label {int(labels.max())} outside the {len(class_names)} classes")


def prepare_samples(samples: Iterable[Sample], n: int, size: int, class_names: Sequence[str],
                    fallback_ids: Sequence[int] | None = None, progress: Progress | None = None) -> PreparedSet:
    """Letterbox ``n`` samples into one ``PreparedSet`` (what the agent uses for buffered
    frames); a sample without ``image_id`` gets ``fallback_ids[k]`` (default k + 1)."""
    if n <= 0:
        raise ModelError("no samples to prepare (empty split or scene selection)")
    rgb = np.empty((n, size, size, 3), np.uint8)
    x = np.empty((n, size, size), np.uint8)
    boxes, labels, scenes, names, ids = [], [], [], [], []
    scale = np.empty(n, np.float32)
    orig = np.empty((n, 2), np.int64)
    k = -1
    for k, s in enumerate(samples):
        if k >= n:
            raise ModelError(f"more than the announced {n} samples")
        p = prepare_sample(s, size)
        _check_labels(s.name, p["labels"], class_names)
        rgb[k], x[k], scale[k], orig[k] = p["rgb"], p["x"], p["scale"], p["orig_size"]
        boxes.append(p["boxes"])
        labels.append(p["labels"])
        scenes.append(p["scene"])
        names.append(p["name"])
        ids.append(p["image_id"] if p["image_id"] is not None else
                   (fallback_ids[k] if fallback_ids is not None else k + 1))
        if progress is not None:
            progress(k + 1, n, "prepare")
    if k + 1 != n:
        raise ModelError(f"{k + 1} samples given, {n} announced")
    return PreparedSet(size, rgb, x, boxes, labels, scale, orig, np.asarray(ids, np.int64), scenes,
                       names, list(class_names))


def prepare_frame(s: Sample, size: int, class_names: Sequence[str]) -> tuple[np.ndarray, np.ndarray, float]:
    """One frame as ``prepare_samples([s], 1, ...)`` prepares it, with the same checks: rgb
    (1, S, S, 3) and x (1, S, S) uint8 and the scale (float32, as ``PreparedSet.scale`` holds
    it). A frame that is already S x S uint8 is its own letterbox, so it is used without a copy
    (read-only: the model's input is a float copy)."""
    rgb, x = s.rgb, s.x
    if not (isinstance(rgb, np.ndarray) and isinstance(x, np.ndarray) and rgb.dtype == x.dtype == np.uint8
            and rgb.shape == (size, size, 3) and x.shape == (size, size)
            and rgb.flags.c_contiguous and x.flags.c_contiguous):
        ps = prepare_samples([s], 1, size, class_names)
        return ps.rgb, ps.x, float(ps.scale[0])
    np.asarray(s.boxes, np.float32).reshape(-1, 4)  # what prepare_sample refuses, this refuses too
    _check_labels(s.name, np.asarray(s.labels, np.int64).reshape(-1), class_names)
    return rgb[None], x[None], 1.0


def prepare(dataset, indices: Sequence[int] | None, size: int, progress: Progress | None = None) -> PreparedSet:
    """Decode and letterbox ``dataset[indices]`` (all when None) into one ``PreparedSet``."""
    indices = list(range(len(dataset))) if indices is None else list(indices)
    return prepare_samples((dataset.load(i) for i in indices), len(indices), size, dataset.class_names,
                           [i + 1 for i in indices], progress)


def to_unit(images: np.ndarray) -> torch.Tensor:
    """uint8 (B, S, S[, C]) -> float (B, C, S, S) in [0, 1]: the model's input (it normalises)."""
    t = torch.from_numpy(np.ascontiguousarray(images))
    if t.ndim == 3:
        t = t.unsqueeze(-1)
    return t.permute(0, 3, 1, 2).float().div_(255.0)


def effdet_targets(boxes: Sequence[np.ndarray], labels: Sequence[np.ndarray], scale: np.ndarray,
                   orig_size: np.ndarray) -> dict[str, torch.Tensor]:
    """effdet bench targets: bbox yxyx input pixels, cls 1..N, -1 padded; img_scale/img_size."""
    b = len(boxes)
    m = max([len(x) for x in boxes] + [1])
    bbox = torch.zeros((b, m, 4), dtype=torch.float32)
    cls = torch.full((b, m), -1.0, dtype=torch.float32)
    for i, (bx, lb) in enumerate(zip(boxes, labels)):
        if len(bx):
            bx = torch.as_tensor(bx, dtype=torch.float32)
            bbox[i, : len(bx)] = bx[:, [1, 0, 3, 2]]
            cls[i, : len(bx)] = torch.as_tensor(lb, dtype=torch.float32) + 1
    return {"bbox": bbox, "cls": cls,
            "img_scale": torch.as_tensor(1.0 / np.asarray(scale, np.float32)),
            "img_size": torch.as_tensor(np.asarray(orig_size), dtype=torch.float32)}


@dataclass
class Batch:
    """One batch: rgb (B, 3, S, S) and x (B, 1, S, S) in [0, 1], effdet targets, item indices."""

    index: np.ndarray
    rgb: torch.Tensor
    x: torch.Tensor
    target: dict[str, torch.Tensor]

    def to(self, device) -> "Batch":
        return Batch(self.index, self.rgb.to(device), self.x.to(device),
                     {k: v.to(device) for k, v in self.target.items()})


def hflip(rgb: np.ndarray, x: np.ndarray, boxes: np.ndarray, size: int):
    """Mirror a letterboxed pair and its input-pixel xyxy boxes."""
    boxes = boxes.copy()
    if len(boxes):
        boxes[:, [0, 2]] = size - boxes[:, [2, 0]]
    return rgb[:, ::-1], x[:, ::-1], boxes


def make_batch(ps: PreparedSet, index: Sequence[int], rng: np.random.Generator | None = None) -> Batch:
    """Batch of items ``index``; with an ``rng``, each item is mirrored with probability 0.5."""
    index = np.asarray(index, np.int64)
    rgb, x, boxes = ps.rgb[index], ps.x[index], [ps.boxes[i] for i in index]
    if rng is not None:
        flips = rng.random(len(index)) < 0.5
        if flips.any():
            rgb, x = rgb.copy(), x.copy()
            for k in np.flatnonzero(flips):
                rgb[k], x[k], boxes[k] = hflip(rgb[k], x[k], boxes[k], ps.size)
    return Batch(index, to_unit(rgb), to_unit(x),
                 effdet_targets(boxes, [ps.labels[i] for i in index], ps.scale[index], ps.orig_size[index]))


def epoch_order(n: int, batch_size: int, seed: int, epoch: int, shuffle: bool = True,
                rank: int = 0, world: int = 1, drop_last: bool = False) -> list[np.ndarray]:
    """Index batches for one epoch: a permutation seeded by (seed, epoch), shared by all ranks,
    each rank taking every ``world``-th batch so DDP ranks see disjoint data."""
    order = np.random.default_rng([seed, epoch]).permutation(n) if shuffle else np.arange(n)
    batches = [order[i: i + batch_size] for i in range(0, n, batch_size)]
    if drop_last and batches and len(batches[-1]) < batch_size and len(batches) > 1:
        batches = batches[:-1]
    if world > 1:
        usable = len(batches) - len(batches) % world or len(batches)
        batches = batches[:usable][rank::world]
    return batches
