"""Single-modal detector training through effdet's DetBenchTrain (focal + box loss).

Runs until validation mAP@0.5 stops improving (``TrainConfig.patience``), not for a fixed short
budget: fusion measured on undertrained branches measures an adapter, not fusion.
Optional DDP: launched under ``torchrun`` (gloo on CPU, nccl on CUDA) each rank trains on every
world-th batch of the same seeded permutation; rank 0 validates and writes the checkpoint.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist
from effdet import DetBenchTrain

from detector.coco import score_prepared
from detector.config import TrainConfig
from detector.data import PreparedSet, epoch_order, make_batch
from detector.errors import ModelError
from detector.loop import Progress, fit
from detector.model import RGBXDetector, resolve_device

MODALITIES = ("rgb", "x")


def init_distributed(device: torch.device) -> tuple[int, int]:
    """Join the torchrun process group when launched by torchrun; (rank, world) else (0, 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size()


def branch_input(model: RGBXDetector, modality: str, batch) -> torch.Tensor:
    """The normalised input of one branch, exactly as the model feeds it (same mean/std)."""
    norm = model.normalize_rgb if modality == "rgb" else model.normalize_x
    return norm(getattr(batch, modality))


@torch.no_grad()
def branch_detections(model: RGBXDetector, ps: PreparedSet, modality: str, batch_size: int = 16):
    """Detections (original pixels) of one branch with its own head, in eval mode."""
    branch = getattr(model, modality)
    was = branch.training
    branch.eval()
    dets = []
    try:
        for start in range(0, len(ps), batch_size):
            b = make_batch(ps, range(start, min(len(ps), start + batch_size)))
            maps = model.bifpn(modality, model.backbone(modality, branch_input(model, modality, b)))
            dets += model.decode(*model.branch_outputs(modality, maps), img_scale=b.target["img_scale"])
    finally:
        branch.train(was)
    return dets


def train_detector(model: RGBXDetector, modality: str, train: PreparedSet, val: PreparedSet,
                   cfg: TrainConfig, out_dir: str | Path | None = None, device: str = "auto",
                   progress: Progress | None = None, max_steps_per_epoch: int | None = None) -> dict:
    """Train ``model.<modality>`` (a whole EfficientDet: backbone, BiFPN, head) in place and
    leave it at its best validation epoch; returns metrics (best_map50, epochs, history...).

    With ``out_dir`` a checkpoint ``{modality}_detector.ckpt`` is written every epoch and a
    rerun resumes from it (a finished run returns at once)."""
    if modality not in MODALITIES:
        raise ModelError(f"unknown modality {modality!r} ({', '.join(MODALITIES)})")
    if len(train) == 0 or len(val) == 0:
        raise ModelError(f"{modality} detector: empty train or validation set")
    if list(train.class_names) != list(model.class_names):
        raise ModelError(f"dataset classes {train.class_names} differ from the model's {model.class_names}")
    dev = resolve_device(device)
    rank, world = init_distributed(dev)
    if dev.type == "cuda" and world > 1:
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(dev)
    torch.manual_seed(cfg.seed)
    model.to(dev)
    model.set_trainable(modality)
    branch = getattr(model, modality)
    bench = DetBenchTrain(branch).to(dev)
    net = bench
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(bench, device_ids=[dev.index] if dev.type == "cuda" else None)
    n_batches = len(epoch_order(len(train), cfg.batch_size, cfg.seed, 0))
    if n_batches < world:
        raise ModelError(f"{modality} detector: {n_batches} batches cannot feed {world} processes")

    def batches(epoch: int):
        order = epoch_order(len(train), cfg.batch_size, cfg.seed, epoch, rank=rank, world=world)
        return [(epoch, k, idx) for k, idx in enumerate(order)]

    def step_loss(item):
        epoch, k, idx = item
        rng = np.random.default_rng([cfg.seed, epoch, k, rank])
        b = make_batch(train, idx, rng=rng).to(dev)
        return net(branch_input(model, modality, b), b.target)["loss"]

    def score() -> float:
        v = score_prepared(val, branch_detections(model, val, modality), map50_only=True).stats()["map50"]
        return 0.0 if v is None else v

    ckpt = None
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        ckpt = Path(out_dir) / f"{modality}_detector.ckpt"
    try:
        result = fit(module=branch, params=branch.parameters(), step_loss=step_loss, epoch_batches=batches,
                     score=score, cfg=cfg, checkpoint=ckpt, progress=progress, label=f"{modality} detector",
                     max_steps_per_epoch=max_steps_per_epoch)
    finally:
        model.set_trainable("none")
    return result.as_dict() | {"modality": modality, "train_images": len(train), "val_images": len(val),
                               "world_size": world, "device": str(dev)}


def bn_layers(module: torch.nn.Module) -> list[torch.nn.modules.batchnorm._BatchNorm]:
    """Every BatchNorm layer of ``module``, in module order."""
    return [m for m in module.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


class FrozenStats(torch.nn.Module):
    """A branch that trains with its BatchNorm layers in eval mode (running statistics frozen)."""

    def __init__(self, branch: torch.nn.Module):
        super().__init__()
        self.branch = branch

    def train(self, mode: bool = True) -> "FrozenStats":
        super().train(mode)
        for m in bn_layers(self.branch):
            m.eval()
        return self


def fit_branch_params(model: RGBXDetector, branch: str, params: list[torch.nn.Parameter], train: PreparedSet,
                      val: PreparedSet, cfg: TrainConfig, module: torch.nn.Module | None = None, l2: float = 0.0,
                      progress: Progress | None = None, label: str | None = None,
                      on_step: Callable[[int, int], None] | None = None):
    """Train ``params`` of ``model`` (everything else frozen) with ``branch``'s own detector loss on
    ``train``, early stopping on ``branch``'s validation mAP@0.5; ``l2`` pulls them toward their
    start. ``module`` is what the fit loop trains and restores (default: the branch).
    ``on_step(epoch, k)`` runs before step k of each epoch builds its batch (a teacher that
    relabels ``train`` or follows the student). Returns the fit result; afterwards nothing in
    ``model`` requires grad."""
    for p in model.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    bench = DetBenchTrain(getattr(model, branch))
    start = [(p, p.detach().clone()) for p in params] if l2 else []

    def batches(epoch: int):
        return [(epoch, k, idx) for k, idx in enumerate(epoch_order(len(train), cfg.batch_size, cfg.seed, epoch))]

    def step_loss(item):
        epoch, k, idx = item
        if on_step is not None:
            on_step(epoch, k)
        b = make_batch(train, idx, rng=np.random.default_rng([cfg.seed, epoch, k])).to(model.device)
        loss = bench(branch_input(model, branch, b), b.target)["loss"]
        if start:
            loss = loss + l2 * sum(((p - p0) ** 2).sum() for p, p0 in start)
        return loss

    def score() -> float:
        v = score_prepared(val, branch_detections(model, val, branch), map50_only=True).stats()["map50"]
        return 0.0 if v is None else v

    try:
        return fit(module=module if module is not None else getattr(model, branch), params=params,
                   step_loss=step_loss, epoch_batches=batches, score=score, cfg=cfg, progress=progress,
                   label=label or f"{branch} parameters")
    finally:
        for p in params:
            p.requires_grad_(False)


@torch.no_grad()
def batch_statistics(layers: list, forward, batches) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(mean, var) per BatchNorm layer of ``layers``: the plain average of its batch statistics
    while ``forward(index)`` runs each index list of ``batches`` with those layers in training
    mode (AdaBN; each layer sees the batch-normalised maps of the ones before it). The layers'
    running statistics, momentum and mode are restored afterwards."""
    saved = [(b.running_mean.clone(), b.running_var.clone(), b.num_batches_tracked.clone(), b.momentum, b.training)
             for b in layers]
    for b in layers:
        b.reset_running_stats()
        b.momentum = None  # a plain average over the batches
        b.train()
    try:
        for idx in batches:
            forward(idx)
        return [(b.running_mean.clone(), b.running_var.clone()) for b in layers]
    finally:
        for b, (mu, var, n, mom, mode) in zip(layers, saved):
            b.running_mean.copy_(mu)
            b.running_var.copy_(var)
            b.num_batches_tracked.copy_(n)
            b.momentum = mom
            b.train(mode)


@torch.no_grad()
def adabn_pairs(model: RGBXDetector, ps: PreparedSet, prior: float, batch_size: int = 16) -> list:
    """AdaBN folded into a set's X normalisation: (weight, bias) per layer of ``model.x_norm_layers()``
    that, with the layers' own running statistics, normalise as the statistics (1 - prior) source
    + prior ``ps``'s would (w s / s', b + w (mu - mu') / s', s = sqrt(var + eps)). The buffer's
    statistics are the X backbone's and BiFPN's in training mode over ``ps`` (each layer sees the
    batch-normalised maps of the layers before it, as in AdaBN). ``model`` is unchanged."""
    import copy

    if not 0.0 <= prior <= 1.0:
        raise ModelError(f"AdaBN prior must be in [0, 1], got {prior}")
    if len(ps) < 2:
        raise ModelError(f"AdaBN needs at least 2 frames, got {len(ps)}")
    work = copy.deepcopy(model.x).eval()  # only the BatchNorm layers train (no drop-path)
    layers = bn_layers(work.backbone) + bn_layers(work.fpn)  # the order of x_norm_layers
    if len(layers) != len(model.x_norm_layers()):
        raise ModelError("AdaBN: the X branch's layers do not match its normalisation layers")

    def forward(idx) -> None:
        work.fpn(list(work.backbone(branch_input(model, "x", make_batch(ps, idx).to(model.device)))))

    # near-equal batches: a last batch of one frame has no statistics in a 1x1 map
    batches = [i.tolist() for i in np.array_split(np.arange(len(ps)), -(-len(ps) // batch_size))]
    out = []
    for src, (new_mu, new_var) in zip(model.x_norm_layers(), batch_statistics(layers, forward, batches)):
        mu = (1 - prior) * src.running_mean + prior * new_mu
        var = (1 - prior) * src.running_var + prior * new_var
        s, s_new = torch.sqrt(src.running_var + src.eps), torch.sqrt(var + src.eps)
        w = src.weight.detach()
        out.append(((w * s / s_new).clone(), (src.bias.detach() + w * (src.running_mean - mu) / s_new).clone()))
    return out


def train_x_norm(model: RGBXDetector, train: PreparedSet, val: PreparedSet, cfg: TrainConfig,
                 progress: Progress | None = None, prior: float | None = None) -> tuple[list, list, dict]:
    """A scene's X normalisation: the affine weight and bias of the BatchNorm layers a set
    carries, trained with the X detector's own loss on ``train`` (statistics frozen, everything
    else fixed), early stopping on X's validation mAP@0.5: those of the X backbone and BiFPN
    (``model.x_norm_layers()``) and, when the fused head is a copy of the X head
    (``model.head_is_x``), those of the X head, which the set carries for the fused head; with
    another fused head the X head's stay fixed, so the fit is of what a set can carry. ``prior``:
    start from ``train``'s own statistics mixed in by that prior (``adabn_pairs``) instead of
    the X detector's normalisation. Trains a copy: ``model`` is unchanged. Returns (X pairs,
    head pairs ([] without), fit metrics)."""
    import copy

    if len(train) == 0 or len(val) == 0:
        raise ModelError("X normalisation: empty train or validation set")
    work = copy.deepcopy(model)
    work.set_trainable("none")
    if prior is not None:
        with torch.no_grad():
            for b, (w, bias) in zip(work.x_norm_layers(), adabn_pairs(model, train, prior)):
                b.weight.copy_(w)
                b.bias.copy_(bias)
    head = work.x_head_norm_layers() if work.head_is_x else []
    params = [p for m in work.x_norm_layers() + head for p in (m.weight, m.bias)]
    torch.manual_seed(cfg.seed)
    result = fit_branch_params(work, "x", params, train, val, cfg, module=FrozenStats(work.x), progress=progress,
                               label="x normalisation")
    work.eval()
    head_pairs = [(b.weight.detach().clone(), b.bias.detach().clone()) for b in head]
    return work.x_norm_pairs(), head_pairs, result.as_dict() | {"parameters": sum(p.numel() for p in params), "prior": prior,
                                                    "train_images": len(train), "val_images": len(val)}
