"""One training loop for every part (branch, fusion set, classifier): AdamW, linear warmup +
cosine decay, per-epoch validation, early stopping on a validation score, and an atomic
per-epoch checkpoint that a rerun resumes from (same epoch, optimiser, schedule and RNG), in
safetensors with its structure as JSON in the header: nothing is unpickled.

Why shared: the three trainings differ only in what a step computes and what is scored; the
stopping/resume rules must be identical or results are not comparable."""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import torch
import torch.distributed as dist

from detector.config import TrainConfig
from detector.errors import ModelError
from detector.files import atomic_write

Progress = Callable[[int, int, str], None]
CKPT_VERSION = 2  # 2: safetensors + JSON header (1 was a torch pickle)


def lr_lambda(cfg: TrainConfig, total_steps: int) -> Callable[[int], float]:
    """Linear warmup over ``cfg.warmup_steps`` then cosine to 1 % of the base rate."""
    warm = max(0, min(cfg.warmup_steps, total_steps // 4))

    def f(step: int) -> float:
        if warm and step < warm:
            return (step + 1) / warm
        t = (step - warm) / max(1, total_steps - warm)
        return 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))

    return f


@dataclass
class FitResult:
    best_score: float
    best_epoch: int
    epochs: int
    stopped: str  # patience | max_epochs
    history: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    score_name: str = "map50"

    def as_dict(self) -> dict:
        return {f"best_{self.score_name}": self.best_score, "best_epoch": self.best_epoch, "epochs": self.epochs,
                "stopped": self.stopped, "history": self.history, "seconds": round(self.seconds, 3)}


def _rank() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


_META_KEY = "rgbx_fit"


def _flatten(obj, tensors: dict[str, torch.Tensor]):
    """``obj`` as JSON, its tensors moved into ``tensors`` under path-like keys (safetensors
    holds the arrays, the header the structure: a checkpoint that never unpickles code)."""
    if isinstance(obj, torch.Tensor):
        key = f"t{len(tensors)}"
        tensors[key] = obj.detach().cpu().contiguous().clone()
        return {"__tensor__": key}
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj):
            return {"__dict__": {k: _flatten(v, tensors) for k, v in obj.items()}}
        return {"__items__": [[k, _flatten(v, tensors)] for k, v in obj.items()]}  # the optimiser's int keys
    if isinstance(obj, (list, tuple)):
        return [_flatten(v, tensors) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ModelError(f"checkpoint: cannot store a {type(obj).__name__}")


def _unflatten(tree, tensors: dict[str, torch.Tensor]):
    if isinstance(tree, list):
        return [_unflatten(v, tensors) for v in tree]
    if isinstance(tree, dict):
        if "__tensor__" in tree:
            return tensors[tree["__tensor__"]]
        if "__items__" in tree:
            return {k: _unflatten(v, tensors) for k, v in tree["__items__"]}
        return {k: _unflatten(v, tensors) for k, v in tree["__dict__"].items()}
    return tree


def _save_atomic(obj: dict, path: Path) -> None:
    from safetensors.torch import save_file

    tensors: dict[str, torch.Tensor] = {}
    tree = _flatten(obj, tensors)
    atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata={_META_KEY: json.dumps(tree)}))


def _load_checkpoint(path: Path, label: str) -> dict:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        ck = _unflatten(json.loads(meta[_META_KEY]), tensors)
    except (SafetensorError, KeyError, ValueError, OSError) as e:
        raise ModelError(f"{path}: not a {label!r} training checkpoint of this rgbx (delete it to start the "
                         f"stage afresh; {str(e)[:80]})") from None
    if ck.get("version") != CKPT_VERSION or ck.get("label") != label:
        raise ModelError(f"{path}: not a {label!r} checkpoint of this rgbx")
    return ck


def _train_epoch(batches: list, opt, sched, params: list, step_loss: Callable[[object], torch.Tensor], label: str,
                 epoch: int) -> list[float]:
    """One pass over ``batches``: the losses; a non-finite loss stops the run with the step named."""
    losses = []
    for k, batch in enumerate(batches):
        opt.zero_grad(set_to_none=True)
        loss = step_loss(batch)
        if not torch.isfinite(loss):
            raise ModelError(f"{label}: loss became {loss.item()} at epoch {epoch} step {k}")
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    return losses


def fit(*, module: torch.nn.Module, params: Iterable[torch.nn.Parameter],
        step_loss: Callable[[object], torch.Tensor], epoch_batches: Callable[[int], list],
        score: Callable[[], float], cfg: TrainConfig, checkpoint: Path | None = None,
        progress: Progress | None = None, label: str = "train",
        max_steps_per_epoch: int | None = None, score_name: str = "map50") -> FitResult:
    """Train ``params`` of ``module`` until ``score()`` (higher is better) stops improving.

    ``step_loss(batch)`` returns the loss of one batch (graph attached); ``epoch_batches(e)``
    the batches of epoch e (seeded by the caller). ``module``'s state dict is what the
    checkpoint holds and what is restored to the best epoch at the end. With torch.distributed
    initialised, rank 0 scores and writes, and broadcasts the score so every rank stops at the
    same epoch.
    """
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ModelError(f"{label}: nothing to train (no parameter requires grad)")
    rank, world = _rank()
    torch.manual_seed(cfg.seed + rank)
    steps_per_epoch = len(epoch_batches(0))
    cap = max_steps_per_epoch or cfg.max_batches
    if cap:
        steps_per_epoch = min(steps_per_epoch, cap)
    if steps_per_epoch == 0:
        raise ModelError(f"{label}: no training batches")
    total = max(1, steps_per_epoch * cfg.max_epochs)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg, total))
    start, best, best_epoch, bad, history, best_state = 0, -1.0, -1, 0, [], None
    if checkpoint is not None and checkpoint.is_file():
        ck = _load_checkpoint(checkpoint, label)
        module.load_state_dict(ck["module"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        start, best, best_epoch, bad = ck["epoch"] + 1, ck["best"], ck["best_epoch"], ck["bad"]
        history, best_state = ck["history"], ck["best_state"]
        torch.set_rng_state(ck["rng"])
        if ck.get("stopped") == "patience" or start >= cfg.max_epochs:
            module.load_state_dict(best_state)
            return FitResult(best, best_epoch, start, ck["stopped"], history, ck.get("seconds", 0.0), score_name)
    t0 = time.perf_counter()
    seconds = 0.0 if checkpoint is None or not history else history[-1].get("seconds_total", 0.0)
    stopped = "max_epochs"
    for epoch in range(start, cfg.max_epochs):
        module.train()
        te = time.perf_counter()
        losses = _train_epoch(epoch_batches(epoch)[:steps_per_epoch], opt, sched, params, step_loss, label, epoch)
        epoch_s = time.perf_counter() - te
        value = None
        if (epoch + 1) % max(1, cfg.eval_every) == 0 or epoch == cfg.max_epochs - 1:
            scored = torch.tensor([score() if rank == 0 else 0.0], dtype=torch.float64)
            if world > 1:
                dist.broadcast(scored, 0)
            value = float(scored.item())
            if value > best + cfg.min_delta or best_state is None:
                best, best_epoch, bad = value, epoch, 0
                best_state = {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}
            elif best > 0:  # patience counts only once the score has left zero (learning began)
                bad += 1
        seconds += time.perf_counter() - t0
        t0 = time.perf_counter()
        history.append({"epoch": epoch, "loss": sum(losses) / len(losses), f"val_{score_name}": value,
                        "lr": opt.param_groups[0]["lr"], "epoch_seconds": round(epoch_s, 3),
                        "seconds_total": round(seconds, 3)})
        if bad >= cfg.patience:
            stopped = "patience"
        done = stopped == "patience" or epoch == cfg.max_epochs - 1
        if checkpoint is not None and rank == 0:
            _save_atomic({"version": CKPT_VERSION, "label": label, "module": module.state_dict(),
                          "opt": opt.state_dict(), "sched": sched.state_dict(), "epoch": epoch,
                          "best": best, "best_epoch": best_epoch, "bad": bad, "history": history,
                          "best_state": best_state, "rng": torch.get_rng_state(),
                          "stopped": stopped if done else None, "seconds": seconds}, checkpoint)
        if progress is not None:
            val = "not scored" if value is None else f"{value:.3f}"
            progress(epoch + 1, cfg.max_epochs, f"{label} loss {history[-1]['loss']:.3f} val {score_name} {val}")
        if stopped == "patience":
            break
    module.load_state_dict(best_state)
    return FitResult(best, best_epoch, len(history), stopped, history, seconds, score_name)
