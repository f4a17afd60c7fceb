"""Frozen-feature cache: the BiFPN maps of both branches, the pooled RGB feature and the effdet
anchor labels of each sample, computed ONCE, so fusion sets and the classifier train without
running a backbone (the product's speed lever) and without re-labelling anchors every step
(a noticeable share of a cached step).

Storage: one stacked array per key, fp16 for features; in memory, or on disk as ``KEY.npy``
files (memory-mapped on load). ``arrays(i)`` / ``from_arrays`` give one sample as a plain
dict of arrays so the agent can keep cache items in its own store.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from effdet.anchors import AnchorLabeler

from detector.data import PreparedSet, make_batch
from detector.errors import ModelError
from detector.files import atomic_folder
from detector.loop import Progress
from detector.model import Features, RGBXDetector

CACHE_VERSION = 1
_GT_KEYS = ("gt_boxes", "gt_labels")  # ragged per sample: stored concatenated with offsets


def anchor_labeler(model: RGBXDetector) -> AnchorLabeler:
    """effdet's labeler for the model's anchors (as DetBenchTrain builds it)."""
    return AnchorLabeler(model.anchors, model.config.x.num_classes, match_threshold=0.5)


def label_targets(labeler: AnchorLabeler, target: dict[str, torch.Tensor], num_levels: int) -> dict[str, torch.Tensor]:
    """Anchor labels of a batch in the keys DetBenchTrain reads when it has no labeler
    (computed on the anchors' device, so a CUDA model labels on the GPU)."""
    dev = labeler.anchors.boxes.device
    cls_t, box_t, num_pos = labeler.batch_label_anchors(target["bbox"].to(dev), target["cls"].to(dev))
    out = {f"label_cls_{l}": cls_t[l] for l in range(num_levels)}
    out.update({f"label_bbox_{l}": box_t[l] for l in range(num_levels)})
    out["label_num_positives"] = num_pos
    return out


class FeatureCache:
    """Cached frozen features of N samples. Keys (N leading): ``rgb_l``/``x_l`` (C, H_l, W_l)
    fp16, ``pooled`` (D,) fp16, ``label_cls_l`` (H_l, W_l, A) int8 (int16 past 126 classes), ``label_bbox_l``
    (H_l, W_l, 4A) fp32, ``label_num_positives``, ``img_scale`` (original/input), ``orig_size``
    (w, h), ``image_id``; ragged ground truth in original pixels; scenes and class names."""

    def __init__(self, data: dict[str, np.ndarray], offsets: np.ndarray, scenes: Sequence[str | None],
                 class_names: Sequence[str], num_levels: int):
        self.data, self.offsets = data, np.asarray(offsets, np.int64)
        self.scenes, self.class_names, self.num_levels = list(scenes), list(class_names), num_levels

    def __len__(self) -> int:
        return len(self.scenes)

    # ------------------------------------------------------------------ building
    @classmethod
    @torch.no_grad()
    def build(cls, model: RGBXDetector, ps: PreparedSet, batch_size: int = 16,
              progress: Progress | None = None, x_set: str | None = None) -> "FeatureCache":
        """Run the frozen backbones + BiFPNs once over ``ps`` (eval mode) and label anchors.
        ``x_set``: X maps as that set sees them (a set with its own X normalisation)."""
        if list(ps.class_names) != list(model.class_names):
            raise ModelError(f"dataset classes {ps.class_names} differ from the model's {model.class_names}")
        if ps.size != model.image_size:
            raise ModelError(f"samples prepared at {ps.size} px, model expects {model.image_size} px")
        was = model.training
        model.eval()
        labeler = anchor_labeler(model)
        cls_dtype = torch.int8 if model.config.x.num_classes < 127 else torch.int16
        parts: dict[str, list[np.ndarray]] = {}
        try:
            for start in range(0, len(ps), batch_size):
                b = make_batch(ps, range(start, min(len(ps), start + batch_size)))
                f = model.frozen_features(b.rgb.to(model.device), b.x.to(model.device), x_set=x_set)
                lab = label_targets(labeler, b.target, model.num_levels)
                for l in range(model.num_levels):
                    parts.setdefault(f"rgb_{l}", []).append(f.rgb[l].half().cpu().numpy())
                    parts.setdefault(f"x_{l}", []).append(f.x[l].half().cpu().numpy())
                    parts.setdefault(f"label_cls_{l}", []).append(lab[f"label_cls_{l}"].to(cls_dtype).cpu().numpy())
                    parts.setdefault(f"label_bbox_{l}", []).append(lab[f"label_bbox_{l}"].float().cpu().numpy())
                parts.setdefault("pooled", []).append(f.pooled.half().cpu().numpy())
                parts.setdefault("label_num_positives", []).append(lab["label_num_positives"].float().cpu().numpy())
                if progress is not None:
                    progress(min(len(ps), start + batch_size), len(ps), "cache")
        finally:
            model.train(was)
        data = {k: np.concatenate(v) for k, v in parts.items()}
        gts = [ps.gt_original(i) for i in range(len(ps))]
        data["gt_boxes"] = np.concatenate([g[0] for g in gts]).astype(np.float32).reshape(-1, 4)
        data["gt_labels"] = np.concatenate([g[1] for g in gts]).astype(np.int64)
        data["img_scale"] = (1.0 / ps.scale).astype(np.float32)
        data["orig_size"] = ps.orig_size.astype(np.int64)
        data["image_id"] = ps.image_ids.astype(np.int64)
        offsets = np.concatenate([[0], np.cumsum([len(g[1]) for g in gts])])
        return cls(data, offsets, ps.scenes, ps.class_names, model.num_levels)

    @torch.no_grad()
    def with_x_set(self, model: RGBXDetector, ps: PreparedSet, x_set: str, batch_size: int = 16,
                   progress: Progress | None = None) -> "FeatureCache":
        """This cache with its X maps as set ``x_set`` sees them (its own X normalisation),
        recomputed from ``ps``, the same frames in the same order; the RGB maps, pooled vector
        and anchor labels do not depend on the X branch and are shared, not recomputed (what
        ``build(..., x_set=)`` gives, at the X branch's cost alone)."""
        if list(np.asarray(ps.image_ids).tolist()) != self.data["image_id"].tolist():
            raise ModelError("with_x_set: the prepared frames are not this cache's frames in its order")
        was = model.training
        model.eval()
        maps: dict[str, list[np.ndarray]] = {}
        try:
            for start in range(0, len(ps), batch_size):
                b = make_batch(ps, range(start, min(len(ps), start + batch_size)))
                _, t = model.inputs(b.rgb.to(model.device), b.x.to(model.device))
                for l, m in enumerate(model.x_maps(t, [x_set] * t.shape[0])):
                    maps.setdefault(f"x_{l}", []).append(m.half().cpu().numpy())
                if progress is not None:
                    progress(min(len(ps), start + batch_size), len(ps), "cache")
        finally:
            model.train(was)
        data = dict(self.data) | {k: np.concatenate(v) for k, v in maps.items()}
        return FeatureCache(data, self.offsets, self.scenes, self.class_names, self.num_levels)

    # ------------------------------------------------------------------ items as plain arrays
    def arrays(self, i: int) -> dict[str, np.ndarray]:
        """Sample i as a dict of arrays (copies), self-contained: scene and class names included."""
        if not 0 <= i < len(self):
            raise IndexError(f"cache item {i} out of range ({len(self)})")
        a, b = self.offsets[i], self.offsets[i + 1]
        out = {k: np.array(v[i]) for k, v in self.data.items() if k not in _GT_KEYS}
        out["gt_boxes"] = np.array(self.data["gt_boxes"][a:b])
        out["gt_labels"] = np.array(self.data["gt_labels"][a:b])
        out["scene"] = np.array("" if self.scenes[i] is None else self.scenes[i])
        out["class_names"] = np.array(self.class_names)
        return out

    @classmethod
    def from_arrays(cls, items: Sequence[dict[str, np.ndarray]]) -> "FeatureCache":
        """Rebuild a cache from ``arrays(i)`` dicts (e.g. read back from the agent's store)."""
        if not items:
            raise ModelError("cannot build a feature cache from zero items")
        names = [str(n) for n in items[0]["class_names"]]
        keys = [k for k in items[0] if k not in _GT_KEYS + ("scene", "class_names")]
        for k, it in enumerate(items):
            if [str(n) for n in it["class_names"]] != names:
                raise ModelError(f"cache item {k}: class names {list(it['class_names'])} differ from {names}")
            if set(it) != set(items[0]):
                raise ModelError(f"cache item {k}: keys differ from item 0")
        try:
            data = {key: np.stack([it[key] for it in items]) for key in keys}
        except ValueError as e:
            raise ModelError(f"cache items do not stack (features of different models or sizes): {e}") from None
        data["gt_boxes"] = np.concatenate([np.asarray(it["gt_boxes"], np.float32).reshape(-1, 4) for it in items])
        data["gt_labels"] = np.concatenate([np.asarray(it["gt_labels"], np.int64).reshape(-1) for it in items])
        offsets = np.concatenate([[0], np.cumsum([len(it["gt_labels"]) for it in items])])
        scenes = [str(it["scene"]) or None for it in items]
        levels = sum(1 for k in keys if k.startswith("rgb_"))
        return cls(data, offsets, scenes, names, levels)

    def subset(self, idx: Sequence[int]) -> "FeatureCache":
        idx = np.asarray(list(idx), np.int64)
        data = {k: v[idx] for k, v in self.data.items() if k not in _GT_KEYS}
        spans = [(self.offsets[i], self.offsets[i + 1]) for i in idx]
        data["gt_boxes"] = np.concatenate([self.data["gt_boxes"][a:b] for a, b in spans] or [np.zeros((0, 4), np.float32)])
        data["gt_labels"] = np.concatenate([self.data["gt_labels"][a:b] for a, b in spans] or [np.zeros(0, np.int64)])
        offsets = np.concatenate([[0], np.cumsum([b - a for a, b in spans])])
        return FeatureCache(data, offsets, [self.scenes[i] for i in idx], self.class_names, self.num_levels)

    def indices(self, scenes: set[str] | None = None) -> list[int]:
        return [i for i, s in enumerate(self.scenes) if scenes is None or s in scenes]

    # ------------------------------------------------------------------ disk
    def save(self, path: str | Path) -> Path:
        """Write ``KEY.npy`` files + ``cache.json`` into a temp folder, then rename into place."""
        path = Path(path)
        with atomic_folder(path) as tmp:
            for k, v in self.data.items():
                np.save(tmp / f"{k}.npy", np.ascontiguousarray(v))
            np.save(tmp / "offsets.npy", self.offsets)
            (tmp / "cache.json").write_text(json.dumps({"version": CACHE_VERSION, "scenes": self.scenes,
                                                        "class_names": self.class_names,
                                                        "num_levels": self.num_levels, "keys": sorted(self.data)}))
        return path

    @classmethod
    def load(cls, path: str | Path, mmap: bool = True) -> "FeatureCache":
        path = Path(path)
        meta_path = path / "cache.json"
        if not meta_path.is_file():
            raise ModelError(f"{path}: not a feature cache (cache.json missing)")
        meta = json.loads(meta_path.read_text())
        if meta.get("version") != CACHE_VERSION:
            raise ModelError(f"{meta_path}: cache version {meta.get('version')} is not {CACHE_VERSION}")
        data = {}
        for k in meta["keys"]:
            f = path / f"{k}.npy"
            if not f.is_file():
                raise ModelError(f"{f}: cache array missing")
            data[k] = np.load(f, mmap_mode="r" if mmap else None)
        return cls(data, np.load(path / "offsets.npy"), meta["scenes"], meta["class_names"], meta["num_levels"])

    # ------------------------------------------------------------------ tensors for training
    def features(self, idx: Sequence[int], device=None, dtype=torch.float32) -> Features:
        idx = np.asarray(idx, np.int64)

        def t(key):
            return torch.from_numpy(np.ascontiguousarray(self.data[key][idx])).to(device=device, dtype=dtype)

        return Features([t(f"rgb_{l}") for l in range(self.num_levels)],
                        [t(f"x_{l}") for l in range(self.num_levels)], t("pooled"))

    def targets(self, idx: Sequence[int], device=None) -> dict[str, torch.Tensor]:
        """Precomputed anchor labels in DetBenchTrain's keys (cls as int64, as its loss expects)."""
        idx = np.asarray(idx, np.int64)
        out = {}
        for l in range(self.num_levels):
            out[f"label_cls_{l}"] = torch.from_numpy(self.data[f"label_cls_{l}"][idx].astype(np.int64)).to(device)
            out[f"label_bbox_{l}"] = torch.from_numpy(np.ascontiguousarray(self.data[f"label_bbox_{l}"][idx])).to(device)
        out["label_num_positives"] = torch.from_numpy(np.ascontiguousarray(self.data["label_num_positives"][idx])).to(device)
        return out

    def img_scale(self, idx: Sequence[int]) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(self.data["img_scale"][np.asarray(idx, np.int64)]))

    def gt(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.offsets[i], self.offsets[i + 1]
        return np.asarray(self.data["gt_boxes"][a:b]), np.asarray(self.data["gt_labels"][a:b])

    def pooled(self) -> np.ndarray:
        """All pooled RGB features (N, D) float32: the classifier's training input."""
        return np.asarray(self.data["pooled"], np.float32)

    def nbytes(self) -> int:
        return int(sum(v.nbytes for v in self.data.values()))

