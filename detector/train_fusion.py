"""Fusion-set training with backbones, BiFPNs and head frozen: on the feature cache (the
product's path) or from full forward passes (the benchmark's baseline; same loss, same schedule).

Per-scene sets train on their scene's cache items, ``agnostic`` on all, and the ``x-adapter``
control is an agnostic-style set whose RGB input is zeroed (the set's own ``zero_rgb`` flag), so
it measures what an adapter in front of the head gains without fusion.
"""
from __future__ import annotations

import zlib

import numpy as np
import torch
from effdet.anchors import AnchorLabeler
from effdet.loss import DetectionLoss

from detector.bank import AGNOSTIC
from detector.cache import FeatureCache, anchor_labeler, label_targets
from detector.coco import CocoScorer, ground_truth_dict, results_list
from detector.config import TrainConfig
from detector.data import PreparedSet, epoch_order, make_batch
from detector.errors import ModelError
from detector.loop import Progress, fit
from detector.model import RGBXDetector


def detection_loss(model: RGBXDetector) -> DetectionLoss:
    """effdet's focal + box loss for the fused head (the X branch's effdet config)."""
    return DetectionLoss(model.x.config)


def _loss(model: RGBXDetector, loss_fn: DetectionLoss, feats, names: list[str], targets: dict) -> torch.Tensor:
    cls_out, box_out = model.head_outputs(model.fuse(feats, names), names)
    levels = model.num_levels
    loss, _, _ = loss_fn(cls_out, box_out, [targets[f"label_cls_{l}"] for l in range(levels)],
                         [targets[f"label_bbox_{l}"] for l in range(levels)], targets["label_num_positives"])
    return loss


def cached_loss(model: RGBXDetector, name: str, cache: FeatureCache, idx, loss_fn: DetectionLoss | None = None) -> torch.Tensor:
    """Loss of set ``name`` on cache items ``idx`` (features fp16 -> fp32, labels precomputed)."""
    dev = model.device
    return _loss(model, loss_fn or detection_loss(model), cache.features(idx, dev), [name] * len(idx),
                 cache.targets(idx, dev))


def full_forward_loss(model: RGBXDetector, name: str, ps: PreparedSet, idx, loss_fn: DetectionLoss | None = None,
                      labeler: AnchorLabeler | None = None) -> torch.Tensor:
    """The same loss from images: frozen backbones + BiFPNs run (no grad), anchors labelled now."""
    dev = model.device
    b = make_batch(ps, idx)
    with torch.no_grad():
        feats = model.frozen_features(b.rgb.to(dev), b.x.to(dev)).detach()
    targets = label_targets(labeler or anchor_labeler(model), b.target, model.num_levels)
    return _loss(model, loss_fn or detection_loss(model), feats, [name] * len(idx),
                 {k: v.to(dev) for k, v in targets.items()})


@torch.no_grad()
def cache_detections(model: RGBXDetector, set_names, cache: FeatureCache, batch_size: int = 32):
    """Detections (original pixels) of cache items routed to ``set_names`` (one name for all,
    or one per item)."""
    names = [set_names] * len(cache) if isinstance(set_names, str) else list(set_names)
    was = model.training
    model.eval()
    dets = []
    try:
        for start in range(0, len(cache), batch_size):
            idx = list(range(start, min(len(cache), start + batch_size)))
            routed = [names[i] for i in idx]
            out = model.head_outputs(model.fuse(cache.features(idx, model.device), routed), routed)
            dets += model.decode(*out, img_scale=cache.img_scale(idx))
    finally:
        model.train(was)
    return dets


def cache_scorer(cache: FeatureCache, dets, map50_only: bool = False) -> CocoScorer:
    """pycocotools scorer of detections against the cache's ground truth."""
    gts = [cache.gt(i) for i in range(len(cache))]
    ids = cache.data["image_id"].tolist()
    gt = ground_truth_dict(ids, cache.data["orig_size"].tolist(), [g[0] for g in gts], [g[1] for g in gts],
                           cache.class_names)
    return CocoScorer(gt, results_list(ids, dets), map50_only=map50_only)


def evaluate_set_on_cache(model: RGBXDetector, name: str, cache: FeatureCache) -> float:
    """COCO mAP@0.5 of set ``name`` on a cache (0.0 when the cache has no ground truth boxes)."""
    return score_set_on_cache(model, name, cache)[0]


def score_set_on_cache(model: RGBXDetector, name: str, cache: FeatureCache, draws: int = 0,
                       seed: int = 0) -> tuple[float, list[float | None]]:
    """(mAP@0.5, its value on ``draws`` bootstrap resamples of the cache's items). The resamples
    depend only on the cache and the seed, so two sets scored alike give paired draws."""
    s = cache_scorer(cache, cache_detections(model, name, cache), map50_only=True)
    v = s.stats()["map50"]
    return (0.0 if v is None else float(v)), s.bootstrap_values(n=draws, seed=seed)


def set_init_seed(seed: int, name: str) -> int:
    """The seed of a fresh set's random init: from the run's seed and the set's name, so a set
    starts the same whatever ran before it in the process (a resumed run and an uninterrupted
    one used to get different sets from the global generator)."""
    return (seed * 1_000_003 + zlib.crc32(name.encode())) % 2**31


def _prepare_set(model: RGBXDetector, name: str, init_from: str | None, class_names, seed: int) -> None:
    if list(class_names) != list(model.class_names):
        raise ModelError(f"data classes {list(class_names)} differ from the model's {model.class_names}")
    if init_from is not None and init_from not in model.sets:
        raise ModelError(f"cannot initialise {name!r} from unknown set {init_from!r}; bank has: {', '.join(model.sets)}")
    if name not in model.sets:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(set_init_seed(seed, name))
            model.add_set(name, init_from=init_from)


def _trained_module(model: RGBXDetector, name: str, train_head: bool | None) -> torch.nn.Module:
    """The set, plus the fused head when it trains. The head is SHARED by every set, so with
    ``FusionConfig.head == "trained"`` it trains only together with ``agnostic`` by default
    (the first set train_base trains); later sets learn against that head instead of moving it
    under the sets already trained. (Its parameters still require grad then, but are in no
    optimiser and stay in eval mode.)"""
    if train_head is None:
        train_head = model.config.fusion.head == "trained" and name == AGNOSTIC
    if train_head and model.config.fusion.head != "trained":
        raise ModelError(f"train_head=True needs FusionConfig.head == 'trained' (this model: {model.config.fusion.head!r})")
    return torch.nn.ModuleList([model.bank[name]] + ([model.head] if train_head else []))


def train_fusion_set(model: RGBXDetector, name: str, train_cache: FeatureCache, val_cache: FeatureCache,
                     init_from: str | None = None, cfg: TrainConfig | None = None,
                     progress: Progress | None = None, checkpoint=None, train_head: bool | None = None,
                     l2_to_init: float = 0.0) -> dict:
    """Train fusion set ``name`` (created fresh, or as a copy of ``init_from``, when missing) on
    cached features until mAP@0.5 on ``val_cache`` stops improving; the set is left at its best
    epoch. ``l2_to_init`` adds that weight times the squared distance of the trained parameters
    from where they started (a set grown from ``init_from`` then learns a delta pulled toward
    zero instead of drifting on a small buffer). Returns metrics: best_map50, best_epoch, epochs,
    stopped, history, seconds, ..."""
    cfg = cfg or TrainConfig(lr=1e-3, max_epochs=30, patience=4)
    if len(train_cache) == 0 or len(val_cache) == 0:
        raise ModelError(f"fusion set {name!r}: empty training or validation cache")
    _prepare_set(model, name, init_from, train_cache.class_names, cfg.seed)
    model.eval()
    model.set_trainable(f"fusion:{name}")
    loss_fn = detection_loss(model)
    module = _trained_module(model, name, train_head)
    start = [(p, p.detach().clone()) for p in module.parameters()] if l2_to_init else []

    def batches(epoch: int):
        return epoch_order(len(train_cache), cfg.batch_size, cfg.seed, epoch)

    def step_loss(idx):
        loss = cached_loss(model, name, train_cache, idx, loss_fn)
        if start:
            loss = loss + l2_to_init * sum(((p - p0) ** 2).sum() for p, p0 in start)
        return loss

    try:
        result = fit(module=module, params=module.parameters(), step_loss=step_loss,
                     epoch_batches=batches, score=lambda: evaluate_set_on_cache(model, name, val_cache),
                     cfg=cfg, checkpoint=checkpoint, progress=progress, label=f"fusion:{name}")
    finally:
        model.set_trainable("none")
    return result.as_dict() | {"set": name, "init_from": init_from, "train_items": len(train_cache),
                               "val_items": len(val_cache), "source": "cache", "trained_head": len(module) > 1,
                               "l2_to_init": l2_to_init}


def train_fusion_set_full(model: RGBXDetector, name: str, train: PreparedSet, val_cache: FeatureCache,
                          init_from: str | None = None, cfg: TrainConfig | None = None,
                          progress: Progress | None = None, max_steps_per_epoch: int | None = None,
                          train_head: bool | None = None) -> dict:
    """Baseline: the same training with every step running the frozen backbones and BiFPNs on
    images and labelling anchors on the fly (what caching saves). Validation uses the cache so
    only the training step differs."""
    cfg = cfg or TrainConfig(lr=1e-3, max_epochs=30, patience=4)
    _prepare_set(model, name, init_from, train.class_names, cfg.seed)
    model.eval()
    model.set_trainable(f"fusion:{name}")
    loss_fn, labeler = detection_loss(model), anchor_labeler(model)
    module = _trained_module(model, name, train_head)
    try:
        result = fit(module=module, params=module.parameters(),
                     step_loss=lambda idx: full_forward_loss(model, name, train, idx, loss_fn, labeler),
                     epoch_batches=lambda e: epoch_order(len(train), cfg.batch_size, cfg.seed, e),
                     score=lambda: evaluate_set_on_cache(model, name, val_cache), cfg=cfg,
                     progress=progress, label=f"fusion:{name}", max_steps_per_epoch=max_steps_per_epoch)
    finally:
        model.set_trainable("none")
    return result.as_dict() | {"set": name, "init_from": init_from, "train_items": len(train), "source": "full"}


def scene_split(cache: FeatureCache, scene: str) -> FeatureCache:
    """The cache items of one scene (ModelError when there are none)."""
    idx = cache.indices({scene})
    if not idx:
        raise ModelError(f"no cached samples of scene {scene!r} (cache has: {sorted(set(map(str, cache.scenes)))})")
    return cache.subset(idx)


def holdout_split(n: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded (train, held-out) index split; at least one item on each side when n >= 2."""
    order = np.random.default_rng(seed).permutation(n)
    k = min(n - 1, max(1, round(n * fraction))) if n >= 2 else 0
    return np.sort(order[k:]), np.sort(order[:k])
