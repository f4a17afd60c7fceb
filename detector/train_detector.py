"""Single-modal detector training through effdet's DetBenchTrain (focal + box loss).

Runs until validation mAP@0.5 stops improving (``TrainConfig.patience``), not for a fixed short
budget: fusion measured on undertrained branches measures an adapter, not fusion (DESIGN.md 8).
Optional DDP: launched under ``torchrun`` (gloo on CPU, nccl on CUDA) each rank trains on every
world-th batch of the same seeded permutation; rank 0 validates and writes the checkpoint.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from effdet import DetBenchPredict, DetBenchTrain, EfficientDet

from detector.branch import build_branch
from detector.coco import from_effdet, score_prepared
from detector.config import BranchConfig, TrainConfig
from detector.data import PreparedSet, epoch_order, make_batch
from detector.errors import ModelError
from detector.loop import Progress, fit

MODALITIES = ("rgb", "x")


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` takes CUDA when present; ``cuda`` without a GPU is a ModelError."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ModelError("--device cuda: no CUDA device is available")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise ModelError(f"unknown device {device!r} (auto, cpu, cuda)")
    return torch.device(device)


def init_distributed(device: torch.device) -> tuple[int, int]:
    """Join the torchrun process group when launched by torchrun; (rank, world) else (0, 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size()


def branch_detections(model: EfficientDet, ps: PreparedSet, modality: str, device: torch.device,
                      batch_size: int = 16, in_chans: int | None = None):
    """Detections of one branch on a prepared set (original pixels), in eval mode."""
    bench = DetBenchPredict(model).to(device).eval()
    dets = []
    with torch.no_grad():
        for start in range(0, len(ps), batch_size):
            b = make_batch(ps, range(start, min(len(ps), start + batch_size)), in_chans={modality: in_chans})
            info = {"img_scale": b.target["img_scale"].to(device), "img_size": b.target["img_size"].to(device)}
            dets += from_effdet(bench(getattr(b, modality).to(device), info))
    return dets


def train_detector(branch_cfg: BranchConfig, modality: str, train: PreparedSet, val: PreparedSet,
                   cfg: TrainConfig, out_dir: str | Path | None = None, device: str = "auto",
                   progress: Progress | None = None, init: str | Path | None = None,
                   max_steps_per_epoch: int | None = None) -> tuple[EfficientDet, dict]:
    """Train one modality's EfficientDet; returns the best-epoch model and its metrics.

    With ``out_dir`` a checkpoint ``{modality}_detector.ckpt`` is written every epoch and a
    rerun resumes from it (a finished run returns at once)."""
    if modality not in MODALITIES:
        raise ModelError(f"unknown modality {modality!r} ({', '.join(MODALITIES)})")
    if len(train) == 0 or len(val) == 0:
        raise ModelError(f"{modality} detector: empty train or validation set")
    dev = resolve_device(device)
    rank, world = init_distributed(dev)
    if dev.type == "cuda" and world > 1:
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(dev)
    torch.manual_seed(cfg.seed)
    model = build_branch(branch_cfg, init).to(dev)
    bench = DetBenchTrain(model).to(dev)
    net = bench
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(bench, device_ids=[dev.index] if dev.type == "cuda" else None)
    chans = {modality: branch_cfg.in_chans}
    n_batches = len(epoch_order(len(train), cfg.batch_size, cfg.seed, 0))
    if n_batches < world:
        raise ModelError(f"{modality} detector: {n_batches} batches cannot feed {world} processes")

    def batches(epoch: int):
        order = epoch_order(len(train), cfg.batch_size, cfg.seed, epoch, rank=rank, world=world)
        return [(epoch, k, idx) for k, idx in enumerate(order)]

    def step_loss(item):
        epoch, k, idx = item
        rng = np.random.default_rng([cfg.seed, epoch, k, rank])
        b = make_batch(train, idx, rng=rng, in_chans=chans).to(dev)
        return net(getattr(b, modality), b.target)["loss"]

    def score() -> float:
        v = score_prepared(val, branch_detections(model, val, modality, dev, in_chans=branch_cfg.in_chans)).stats()["map50"]
        return 0.0 if v is None else v

    ckpt = None
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        ckpt = Path(out_dir) / f"{modality}_detector.ckpt"
    result = fit(module=model, params=model.parameters(), step_loss=step_loss, epoch_batches=batches,
                 score=score, cfg=cfg, checkpoint=ckpt, progress=progress, label=f"{modality} detector",
                 max_steps_per_epoch=max_steps_per_epoch)
    metrics = result.as_dict() | {"modality": modality, "train_images": len(train), "val_images": len(val),
                                  "world_size": world, "device": str(dev)}
    return model, metrics
