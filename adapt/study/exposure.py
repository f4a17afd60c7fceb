"""The learning curve: how long must a car drive in a scene its stack never saw before a small
module pays? (`rgbx loso --exposure`.)

For each exposure (frames seen in the hidden scene, from several drives with fresh streets and
traffic), each module variant is fitted on a time-spread buffer of those frames (ground-truth
labels), chosen on its validation block, and scored on the hidden scene's independent stills,
paired with the fallback and the x-adapter copy of the stack it starts from.

Exposure N: ceil(N / 150) drives of the hidden scene only (150 frames each at the plan's 2.5 fps,
one minute of road; drive k has seed plan.seed + 1000 + k, its own street and traffic); the buffer
is at most ``buffer`` of those N frames, spread evenly in time. Each drive's last 20 % (after a
4-frame gap) is the validation block; the rest trains. Nothing reads the scored stills before
scoring; ``split="val"`` scores the val stills instead (to choose the product's module on
validation data). Seeds fixed (training seed 0, bootstrap seed 0 with 200 resamples).

Variants (each on a fresh copy of the stack; parameters counted against the stack's):
  set           a fusion set trained as the job trains it today (from the fallback)
  set-l2        the same, starting at the fallback with an L2 pull toward it (a residual delta)
  set-x         a fresh set whose 1x1 conv starts as the X features (x-passthrough): in front of
                the fused head, a copy of the X head, it starts exactly at the X detector alone,
                the best single modality where the RGB branch never saw the scene
  set-x-l2      the same with an L2 pull toward that start (a residual delta on thermal alone)
  x-adabn       X backbone + BiFPN BatchNorm statistics mixed with the buffer's by a prior
                alpha (no labels), alpha chosen on validation from 0.1, 0.3, 1.0
  x-bn          the X branch's BatchNorm affine parameters trained (statistics frozen), X loss
  x-adapter-fpn zero-initialised bottleneck adapters (rank 8) on the X BiFPN outputs, X loss
  adapter-fpn   the same on both branches' BiFPN outputs, each branch's with its own loss
  x-ft          the whole X detector fine-tuned (baseline row, not a module)
  x-adabn+set   x-adabn, then a fusion set trained on its X features (from the fallback): a
                whole scene module (X statistics + set)
  x-bn+set      the same after x-bn
  bn            x-bn, and the RGB branch's BatchNorm affine trained the same way with the RGB loss
  bn+set        a set trained after bn
  adapter-fpn+set  a set trained after adapter-fpn
  job           not a module: the product's adaptation job on the buffer (the plan's JobConfig, gt
                labels) and the adapted bank it leaves, routed by its classifier, scored on every
                scene's stills (adapt/study/exposure_job.py)
Every X-side variant is then scored in the modes x-adapter and agnostic over its new X features;
the mode (and alpha) with the better validation mAP@0.5 is the one reported.

Labels (``labels``): "gt", the drives' ground truth (what an annotation round trip gives), or
"pseudo": no ground truth anywhere, train and validation blocks alike carry the boxes of the
stack's TEACHER mode scoring at least PSEUDO_THRESHOLD (the job's default). The teacher is the X
detector alone: neither rival the rows are judged against (the fallback set and x-adapter), so
the judgement is not circular, and on the hidden scene's validation stills it beat the other
candidate that is neither, the training-free late fusion (the RGB branch never saw the scene and
its confident false boxes pass through late fusion; docs/results/exposure.md). Its precision and
recall on the buffer against the drives' ground truth are recorded beside the row (evidence
only, nothing is chosen on them). "mean-teacher" (x-bn and x-bn+set only): the same start, but
the train block is labelled anew before every epoch but the first by a mean teacher, the X
detector alone with an exponential moving average (MT_MOMENTUM a step) of the student's
BatchNorm affine, and the set of x-bn+set trains on the last teacher's boxes. Nothing in the
buffer can judge such a fit (a block labelled by the starting teacher stops it after its first
epoch, when it agrees most with that teacher), so each fit runs a fixed number of epochs
(``epochs``, default MT_EPOCHS) and keeps the last, and the row is scored in one fixed mode,
MT_MODE; with ``split="val"`` the row also records every candidate mode (``by_mode``), which is
how epochs and mode are chosen on the val stills before the test stills are read.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from adapt.config import JobConfig
from adapt.job.labels import match_counts
from adapt.study.exposure_plot import kept_label
from adapt.study.exposure_variants import VARIANTS
from detector.cache import FeatureCache
from detector.config import get_preset
from detector.data import make_batch, prepare, prepare_samples
from detector.evaluate import evaluate, format_gain, paired_gain, run_modes
from detector.files import write_json
from detector.fusion import count_parameters
from detector.model import LATE
from detector.train_detector import (FrozenStats, batch_statistics, bn_layers, branch_detections, branch_input,
                                     fit_branch_params)
from detector.train_fusion import train_fusion_set
from scenarios.drive import drive_from_segments, iter_drive
from scenarios.errors import DataError

DRIVE_FRAMES, VAL_FRACTION, GAP = 150, 0.2, 4
ALPHAS = (0.1, 0.3, 1.0)
LABELS = ("gt", "pseudo", "mean-teacher")
MEAN_TEACHER_VARIANTS = ("x-bn", "x-bn+set")
MT_MOMENTUM = 0.99  # fixed before any row ran: one epoch (about 58 steps) moves the teacher half-way
MT_EPOCHS = 10  # chosen with MT_MODE on the val stills of all five scenes (mean_teacher.py --choose)
MT_MODE = "agnostic"
TEACHER = "x"  # chosen on the hidden scenes' validation stills over late fusion (module docstring)
PSEUDO_THRESHOLD = JobConfig.pseudo_threshold  # the job's default, measured on buffered frames


class Adapted(nn.Module):
    """BiFPN whose every output map gets a zero-initialised bottleneck residual: starts exactly at the base."""

    def __init__(self, fpn: nn.Module, channels: int, levels: int, rank: int = 8):
        super().__init__()
        self.fpn = fpn
        self.adapters = nn.ModuleList()
        for _ in range(levels):
            down, up = nn.Conv2d(channels, rank, 1), nn.Conv2d(rank, channels, 1)
            nn.init.zeros_(up.weight)
            nn.init.zeros_(up.bias)
            self.adapters.append(nn.Sequential(down, nn.ReLU(), up))

    def forward(self, feats):
        return [m + a(m) for m, a in zip(self.fpn(feats), self.adapters)]


def buffered_samples(plan, scene: str, n: int, buffer: int):
    """(samples, drives) of exposure n: drives of the hidden scene one after another, thinned to a
    time-spread buffer of at most ``buffer`` frames, as ``((k, i, cut), sample)``: drive k, index i
    in it, and cut, the first index of its validation block. A sample's ``time`` runs on across
    drives (drive k starts where drive k - 1 ended), as one car's or a fleet's merged stream."""
    drives = math.ceil(n / DRIVE_FRAMES)
    keep_every = max(1, math.ceil(n / buffer))  # ceil: the buffer holds at most ``buffer`` frames
    out, seen = [], 0
    for k in range(drives):
        frames = min(DRIVE_FRAMES, n - seen)
        seen += frames
        spec = drive_from_segments(f"expo-{scene}-{k}", [(scene, frames)], seed=plan.seed + 1000 + k,
                                   size=plan.size, modality=plan.modality, fps=plan.drive_fps)
        cut = int(frames * (1 - VAL_FRACTION))
        for i, s in enumerate(iter_drive(spec)):
            if (k * DRIVE_FRAMES + i) % keep_every == 0:
                out.append(((k, i, cut), dataclasses.replace(s, time=k * DRIVE_FRAMES / plan.drive_fps + (s.time or 0.0))))
    return out, drives


def exposure_blocks(samples: list, model):
    """(train, val) PreparedSets of ``buffered_samples``' pairs: each drive's last VAL_FRACTION
    (after GAP frames) validates."""
    train = [s for (_, i, cut), s in samples if i < cut - GAP]
    val = [s for (_, i, cut), s in samples if i >= cut]
    prep = lambda ss: prepare_samples(iter(ss), len(ss), model.image_size, model.class_names)  # noqa: E731
    return prep(train), prep(val)


def pseudo_labelled(base, ps, teacher: str = TEACHER):
    """``ps`` with its boxes replaced by the ``teacher`` mode of ``base`` (score >= PSEUDO_THRESHOLD),
    and the teacher's precision and recall at IoU 0.5 against the boxes it replaced."""
    return relabelled(ps, run_modes(base, ps, [teacher])["detections"][teacher])


def relabelled(ps, dets: list):
    """``ps`` with its boxes replaced by ``dets`` (original pixels) scoring at least
    PSEUDO_THRESHOLD, and their precision and recall at IoU 0.5 against the boxes they replace."""
    out = copy.copy(ps)
    out.boxes, out.labels = [], []
    tp = fp = fn = 0
    for i, d in enumerate(dets):
        keep = d.scores >= PSEUDO_THRESHOLD
        boxes, classes = d.boxes[keep] * ps.scale[i], d.classes[keep]  # original pixels -> input pixels
        a, b, c = match_counts((boxes, classes), (ps.boxes[i], ps.labels[i]))
        tp, fp, fn = tp + a, fp + b, fn + c
        out.boxes.append(boxes.astype(np.float32).reshape(-1, 4))
        out.labels.append(classes.astype(np.int64).reshape(-1))
    quality = {"precision": round(tp / (tp + fp), 3) if tp + fp else None,
               "recall": round(tp / (tp + fn), 3) if tp + fn else None, "boxes": tp + fp}
    return out, quality


def x_fit(model, train_ps, val_ps, module: nn.Module, params: list, cfg, l2: float = 0.0, branch: str = "x",
          on_step=None) -> dict:
    """Train ``params`` with ``branch``'s own detector loss; early stopping on its validation mAP@0.5."""
    r = fit_branch_params(model, branch, params, train_ps, val_ps, cfg, module=module, l2=l2, label=f"{branch} module",
                          on_step=on_step)
    model.eval()
    return {f"best_val_{branch}": round(r.best_score, 4), "epochs": r.epochs, "seconds": round(r.seconds, 1)}


class MeanTeacher:
    """The X detector alone with an exponential moving average of the student's ``params``: before
    step k of epoch e it follows the student's last step, and before each epoch but the first it
    writes its boxes over ``train_ps`` (which the fit reads), scoring them against ``gt_ps``'s
    boxes (evidence only: ``quality``, one entry an epoch)."""

    def __init__(self, student, params: list, train_ps, gt_ps, momentum: float = MT_MOMENTUM):
        self.model = copy.deepcopy(student)
        self.model.eval()
        name = {id(p): n for n, p in student.named_parameters()}
        mine = dict(self.model.named_parameters())
        self.pairs = [(mine[name[id(p)]], p) for p in params]
        self.train_ps, self.gt_ps, self.momentum = train_ps, gt_ps, momentum
        self.quality: list[dict] = []
        self._steps = 0

    @torch.no_grad()
    def __call__(self, epoch: int, k: int) -> None:
        if self._steps:
            for t, s in self.pairs:
                t.mul_(self.momentum).add_(s.detach(), alpha=1 - self.momentum)
        self._steps += 1
        if k == 0 and epoch > 0:
            new, q = relabelled(self.gt_ps, branch_detections(self.model, self.gt_ps, "x"))
            self.train_ps.boxes[:], self.train_ps.labels[:] = new.boxes, new.labels
            self.quality.append({"epoch": epoch, **q})


def fit_set(m, train_ps, val_ps, epochs: int | None, l2: float = 0.0, init: str = "fallback",
            keep_last: bool = False) -> dict:
    """A fusion set "new" trained on the features ``m`` gives: from the fallback (the job's
    recipe) or, with ``init="x"``, from a fresh x-passthrough set (out == X maps at the start).
    ``keep_last``: ``epochs`` epochs, the last kept (no early stopping)."""
    cfg = copy.deepcopy(get_preset(m.config.preset).fusion_train)
    cfg.seed = 0
    cfg.max_epochs = epochs or cfg.max_epochs
    if keep_last:
        cfg.patience = cfg.eval_every = cfg.max_epochs
    if init == "x":
        m.put_set("new", m.bank.new_set(cfg=dataclasses.replace(m.bank.cfg, conv_init="x-passthrough")))
    return train_fusion_set(m, "new", FeatureCache.build(m, train_ps), FeatureCache.build(m, val_ps),
                            init_from=m.config.fallback if init == "fallback" else None, cfg=cfg, l2_to_init=l2)


@torch.no_grad()
def adabn(model, train_ps, alpha: float, source: dict) -> None:
    """X backbone + BiFPN statistics := (1 - alpha) source + alpha buffer (plain average over the buffer)."""
    layers = model.x_norm_layers()

    def forward(idx) -> None:
        model.x.fpn(list(model.x.backbone(branch_input(model, "x", make_batch(train_ps, idx)))))

    batches = [range(s, min(len(train_ps), s + 16)) for s in range(0, len(train_ps), 16)]
    for b, (mu, var), (m0, v0) in zip(layers, batch_statistics(layers, forward, batches), source["x"]):
        b.running_mean.copy_(mu).mul_(alpha).add_((1 - alpha) * m0)
        b.running_var.copy_(var).mul_(alpha).add_((1 - alpha) * v0)
        b.eval()


def _fit_branches(m, train_ps, val_ps, det_cfg, module_and_params) -> dict:
    """X, then RGB: ``module_and_params(branch)`` -> (module the fit restores, parameters), each
    fitted with its own branch's loss; their counts, epochs and seconds summed."""
    info: dict = {"params": 0}
    for branch in ("x", "rgb"):
        module, params = module_and_params(branch)
        info["params"] += sum(p.numel() for p in params)
        r = x_fit(m, train_ps, val_ps, module, params, det_cfg, branch=branch)
        info["seconds"] = round(info.get("seconds", 0) + r.pop("seconds"), 1)
        info |= {k + ("" if k.startswith("best") else f"_{branch}"): v for k, v in r.items()}
    info["epochs"] = info["epochs_x"] + info["epochs_rgb"]
    return info


def run_variant(name: str, base, train_ps, val_ps, world, modes_eval, epochs: int | None = None, mean_teacher=None):
    """(model copy, candidate modes, extra info). The model copy holds the variant. ``mean_teacher``:
    the ground-truth train block (images, and the teacher's quality) when x-bn relabels ``train_ps``
    by a mean teacher."""
    if mean_teacher is not None and name not in MEAN_TEACHER_VARIANTS:
        raise DataError(f"{name}: no mean teacher (only {', '.join(MEAN_TEACHER_VARIANTS)})")
    m = copy.deepcopy(base)
    m.eval()
    info: dict = {}
    det_cfg = copy.deepcopy(get_preset(m.config.preset).train)
    det_cfg.max_epochs, det_cfg.patience, det_cfg.warmup_steps, det_cfg.seed = epochs or 20, 4, 10, 0
    if name in ("set", "set-l2", "set-x", "set-x-l2"):
        r = fit_set(m, train_ps, val_ps, epochs, l2=1.0 if name.endswith("-l2") else 0.0,
                    init="x" if name.startswith("set-x") else "fallback")
        info |= {"params": count_parameters(m.bank["new"]), "epochs": r["epochs"], "seconds": round(r["seconds"], 1)}
        return m, ["fixed:new"], info
    if name.endswith("+set"):  # the X part first, then a set on the features it gives
        m, modes, info = run_variant(name[:-len("+set")], base, train_ps, val_ps, world, modes_eval, epochs,
                                     mean_teacher)
        r = fit_set(m, train_ps, val_ps, epochs or (MT_EPOCHS if mean_teacher is not None else None),
                    keep_last=mean_teacher is not None)
        info["params"] += count_parameters(m.bank["new"])
        info["seconds"] = round(info.get("seconds", 0) + r["seconds"], 1)
        return m, list(dict.fromkeys(modes + ["fixed:new"])), info
    if name == "x-adabn":
        layers = m.x_norm_layers()
        source = {"x": [(b.running_mean.clone(), b.running_var.clone()) for b in layers]}
        info["params"] = sum(2 * b.num_features for b in layers)
        best = None
        for a in ALPHAS:
            adabn(m, train_ps, a, source)
            ev = evaluate(m, world, modes=modes_eval, prepared=val_ps, n_boot=0)
            for mode in modes_eval:
                v = ev["map50"][mode]["all"]
                if best is None or v > best[0]:
                    best = (v, a, mode)
        info |= {"alpha": best[1], "val_choice": round(best[0], 4)}
        adabn(m, train_ps, best[1], source)
        return m, [best[2]], info
    if name == "x-bn":
        params = [p for b in bn_layers(m.x) for p in (b.weight, b.bias)]
        info["params"] = sum(p.numel() for p in params)
        teacher = None if mean_teacher is None else MeanTeacher(m, params, train_ps, mean_teacher)
        if teacher is not None:  # fixed epochs, the last kept: nothing label-free can judge the fit
            det_cfg.max_epochs = epochs or MT_EPOCHS
            det_cfg.patience = det_cfg.eval_every = det_cfg.max_epochs
        info |= x_fit(m, train_ps, val_ps, FrozenStats(m.x), params, det_cfg, on_step=teacher)
        if teacher is not None:
            info["teacher_epochs"] = teacher.quality
    elif name == "bn":  # both branches: each one's BN affine with its own loss (the RGB one never saw the scene either)
        info |= _fit_branches(m, train_ps, val_ps, det_cfg, lambda br: (
            FrozenStats(getattr(m, br)), [p for b in bn_layers(getattr(m, br)) for p in (b.weight, b.bias)]))
    elif name == "x-adapter-fpn":
        ch = m.config.x.fpn_channels or m.x.config.fpn_channels
        m.x.fpn = Adapted(m.x.fpn, ch, m.num_levels)
        params = list(m.x.fpn.adapters.parameters())
        info["params"] = sum(p.numel() for p in params)
        info |= x_fit(m, train_ps, val_ps, m.x.fpn.adapters, params, det_cfg)
    elif name == "adapter-fpn":  # both branches: each one's adapters with its own loss, as "bn" does
        def adapters(br: str):
            b = getattr(m, br)
            b.fpn = Adapted(b.fpn, getattr(m.config, br).fpn_channels or b.config.fpn_channels, m.num_levels)
            return b.fpn.adapters, list(b.fpn.adapters.parameters())
        info |= _fit_branches(m, train_ps, val_ps, det_cfg, adapters)
    elif name == "x-ft":
        params = list(m.x.parameters())
        info["params"] = sum(p.numel() for p in params)
        info |= x_fit(m, train_ps, val_ps, m.x, params, det_cfg)
    else:
        raise DataError(f"unknown variant {name!r} (known: {', '.join(VARIANTS)})")
    return m, list(modes_eval), info


def mt_settings(epochs: int | None) -> dict:
    """What a mean-teacher row was made with (kept beside it; a rerun remakes rows made otherwise)."""
    return {"momentum": MT_MOMENTUM, "epochs": epochs or MT_EPOCHS, "mode": MT_MODE}


def resolve_exposure_labels(labels: str) -> tuple[str, ...]:
    """``--labels`` of the curve: "both" (gt and pseudo), one arm or a comma list of LABELS."""
    arms = ("gt", "pseudo") if labels == "both" else tuple(dict.fromkeys(a for a in labels.split(",") if a))
    bad = [a for a in arms if a not in LABELS]
    if bad or not arms:
        raise DataError(f"--labels {(bad or [labels])[0][:40]!r} unknown (choose from {', '.join(LABELS)}, "
                        f"a comma list of them, or both alone)")
    return arms


def check_labels(labels, variants: list[str]) -> tuple[str, ...]:
    """``labels`` as a tuple of known arms; the mean-teacher arm only with the variants it has."""
    if not labels or any(a not in LABELS for a in labels):
        raise DataError(f"label arms {tuple(labels)!r}: each one of {', '.join(LABELS)}")
    other = [v for v in variants if v not in MEAN_TEACHER_VARIANTS]
    if "mean-teacher" in labels and other:
        raise DataError(f"--labels mean-teacher: variant {other[0]!r} has no mean teacher "
                        f"(only {', '.join(MEAN_TEACHER_VARIANTS)})")
    if "mean-teacher" in labels and MT_MODE == "fixed:new" and "x-bn" in variants:
        raise DataError(f"--labels mean-teacher: x-bn has no set to score in {MT_MODE} (use x-bn+set)")
    return tuple(labels)


def check_variants(names: list[str]) -> list[str]:
    bad = [n for n in names if n not in VARIANTS]
    if bad or not names:
        what = f"unknown {bad[0]!r}" if bad else "none given"
        raise DataError(f"--variants: {what} (known: {', '.join(VARIANTS)})")
    return names


def learning_curve(base, world, plan, scene: str, exposures: list[int], variants: list[str], buffer: int = 600,
                   split: str = "test", epochs: int | None = None, log: Callable[[str], None] = print,
                   done: list[dict] | None = None, on_row: Callable[[dict], None] | None = None,
                   labels: tuple[str, ...] = ("gt",), models_dir: Path | None = None) -> dict:
    """Rows of (exposure, variant): the variant fitted on that exposure's buffer, scored on the
    hidden scene's ``split`` stills with paired gains over the stack's fallback and x-adapter.
    ``done``: rows of an interrupted run (same stack, buffer and split), kept instead of refitted;
    ``on_row`` sees the result after every new row (to save it); ``labels``: the label arms, each
    row carries its own (rows of files from before the arms read as "gt"); ``models_dir``: the folder
    ``base`` was loaded from, for the "job" row (a fresh agent of it runs the product's job)."""
    check_labels(labels, variants)
    base.eval()
    fallback = base.config.fallback
    stack_params = sum(p.numel() for p in base.parameters())
    test_ps = prepare(world, world.indices(scenes={scene}, split=split), base.image_size)
    modes_eval = ["x-adapter", fallback]
    ref = evaluate(base, world, modes=["x", "rgb", LATE, *modes_eval], prepared=test_ps)
    log(f"{scene} {split} stills {len(test_ps)}; base x {ref['map50']['x'][scene]:.3f}, rgb {ref['map50']['rgb'][scene]:.3f}, "
        f"late {ref['map50'][LATE][scene]:.3f}, x-adapter {ref['map50']['x-adapter'][scene]:.3f}, "
        f"{fallback} {ref['map50'][fallback][scene]:.3f}; stack {stack_params} parameters")
    # a mean-teacher row made under other settings (mode, epochs, momentum) is made again
    kept = {(r["exposure"], r["variant"], r.get("labels", "gt")): r for r in done or []
            if r.get("labels") != "mean-teacher" or r.get("mean_teacher") == mt_settings(epochs)}
    # rows of the earlier run that this one does not ask for stay in the file
    rows = [r for key, r in kept.items() if key[0] not in exposures or key[1] not in variants or key[2] not in labels]
    result = {"scene": scene, "split": split, "buffer": buffer,
              "base": {k: ref["map50"][k][scene] for k in ["x", "rgb", LATE, *modes_eval]},
              "stack_params": stack_params, "rows": rows}
    for n in exposures:
        todo = [(name, arm) for arm in labels for name in variants if (n, name, arm) not in kept]
        rows.extend(kept[(n, name, arm)] for arm in labels for name in variants if (n, name, arm) in kept)
        if not todo:
            continue
        t = time.perf_counter()
        samples, drives = buffered_samples(plan, scene, n, buffer)  # rendered once: the module rows' and the job row's
        gt_train, gt_val = exposure_blocks(samples, base)
        log(f"exposure {n}: {drives} drives, buffer train {len(gt_train)} + val {len(gt_val)} ({time.perf_counter() - t:.0f} s)")
        pseudo: dict = {}  # the starting teacher's blocks, made once per exposure for the arms that take them
        for name, arm in todo:
            if name == "job":
                if arm != "gt":  # the job's own pseudo-labels come from the fallback, a rival it is judged against
                    log(f"exposure {n}: the job row takes ground truth only; no {arm} row")
                    continue
                rows.append(_job_row(base, models_dir, world, plan, scene, n, samples, split, drives, stack_params, log))
                if on_row is not None:
                    on_row(result)
                continue
            train_ps, val_ps, teacher = _label_blocks(arm, base, gt_train, gt_val, pseudo, n, epochs, log)
            t = time.perf_counter()
            torch.manual_seed(0)  # per row: a resumed row is the row an uninterrupted run makes
            m, modes, info = run_variant(name, base, train_ps, val_ps, world, modes_eval, epochs,
                                         gt_train if arm == "mean-teacher" else None)
            mode, by_mode = _scored_mode(m, modes, name, arm, world, val_ps, test_ps if split == "val" else None,
                                         ref, fallback, scene)
            res = evaluate(m, world, modes=[mode, "x", "rgb"], prepared=test_ps)
            v = res["map50"][mode][scene]
            row = {"exposure": n, "drives": drives, "train": len(train_ps), "val": len(val_ps), "variant": name,
                   "labels": arm, **teacher, "mode": mode, "map50": round(v, 4), "ci95": res["ci95_map50"][mode][scene],
                   "x_alone": round(res["map50"]["x"][scene], 4), "rgb_alone": round(res["map50"]["rgb"][scene], 4),
                   "vs_fallback": paired_gain(res, mode, ref, fallback, scene),
                   "vs_x_adapter": paired_gain(res, mode, ref, "x-adapter", scene),
                   "params_pct": round(100 * info["params"] / stack_params, 3), **info,
                   **({"by_mode": by_mode} if by_mode else {}), "wall_s": round(time.perf_counter() - t, 1)}
            rows.append(row)
            if on_row is not None:
                on_row(result)
            log(f"| {n} | {name} | {arm} | {mode} | {v:.3f} {row['ci95']} | {format_gain(row['vs_fallback'])} | "
                f"{format_gain(row['vs_x_adapter'])} | {row['x_alone']:.3f} | {info['params']} ({row['params_pct']:.2f} %) | "
                f"{row['wall_s']:.0f} s |")
    return result


def _label_blocks(arm: str, base, gt_train, gt_val, cache: dict, n: int, epochs: int | None,
                  log: Callable[[str], None]):
    """(train, val, teacher info) of one label arm; the starting teacher's blocks go in ``cache``."""
    if arm == "gt":
        return gt_train, gt_val, {}
    if not cache:
        t = time.perf_counter()
        (p_train, q_train), (p_val, _) = pseudo_labelled(base, gt_train), pseudo_labelled(base, gt_val)
        cache.update(train=p_train, val=p_val, quality={"teacher": TEACHER, "threshold": PSEUDO_THRESHOLD, **q_train})
        log(f"exposure {n}: pseudo-labels of {TEACHER} >= {PSEUDO_THRESHOLD}: {q_train['boxes']} boxes on the "
            f"train block, precision {q_train['precision']}, recall {q_train['recall']} against its "
            f"ground truth ({time.perf_counter() - t:.0f} s)")
    train_ps, teacher = cache["train"], {"pseudo": cache["quality"]}
    if arm == "mean-teacher":  # its own lists: the teacher writes over them, the pseudo rows keep theirs
        train_ps = copy.copy(train_ps)
        train_ps.boxes, train_ps.labels = list(train_ps.boxes), list(train_ps.labels)
        teacher["mean_teacher"] = mt_settings(epochs)  # "pseudo" keeps the starting teacher's quality
    return train_ps, cache["val"], teacher


def _scored_mode(m, modes: list[str], name: str, arm: str, world, val_ps, val_stills, ref, fallback: str,
                 scene: str) -> tuple[str, dict]:
    """(the mode a row is scored in, every candidate's score on the val stills or {}). The
    mean-teacher arm's mode is fixed beforehand (MT_MODE), every candidate recorded when
    ``val_stills`` are what the row scores, to choose it; the other arms choose on the buffer's
    validation block, never on the scored stills."""
    if arm == "mean-teacher":
        if MT_MODE not in modes:
            raise DataError(f"{name}: MT_MODE {MT_MODE!r} is not one of its modes {modes}")
        if val_stills is None:
            return MT_MODE, {}
        ev = evaluate(m, world, modes=modes, prepared=val_stills)
        return MT_MODE, {md: {"map50": round(ev["map50"][md][scene], 4),
                              "vs_fallback": paired_gain(ev, md, ref, fallback, scene),
                              "vs_x_adapter": paired_gain(ev, md, ref, "x-adapter", scene)} for md in modes}
    if len(modes) > 1:
        ev = evaluate(m, world, modes=modes, prepared=val_ps, n_boot=0)
        return max(modes, key=lambda md: ev["map50"][md]["all"]), {}
    return modes[0], {}


def _job_row(base, models_dir, world, plan, scene: str, n: int, samples: list, split: str, drives: int,
             stack_params: int, log: Callable[[str], None]) -> dict:
    from adapt.study.exposure_job import job_row

    if models_dir is None:
        raise DataError("the job row needs the stack's folder (learning_curve's models_dir)")
    t = time.perf_counter()
    torch.manual_seed(0)  # as every row: a resumed row is the row an uninterrupted run makes
    got = job_row(base, models_dir, world, plan, scene, samples, split, log)
    j = got["job"]  # train / val: the job's own blocks of the buffer (the rest is its gate's tail and gaps)
    row = {"exposure": n, "drives": drives, "train": j["train_frames"] or 0, "val": j["held_frames"] or 0,
           "buffer": len(samples), "variant": "job", "labels": "gt", **got}
    row["params_pct"] = None if row["params"] is None else round(100 * row["params"] / stack_params, 3)
    row["wall_s"] = round(time.perf_counter() - t, 1)
    top = row["old_scene_top1"]
    known = ", ".join(f"{s} {format_gain(g)}" for s, g in row["known"].items())
    kept = kept_label(j)
    log(f"| {n} | job | {j['status']} ({kept}; {j['accepted_jobs']} of {j['jobs']} jobs accepted) | "
        f"{row['map50']:.3f} {row['ci95']} | "
        f"{format_gain(row['vs_fallback'])} | {format_gain(row['vs_x_adapter'])} | known: {known} | old-scene top-1 "
        f"{top['before']} -> {top['after']} | job {j['seconds']:.0f} s |")
    return row


def stack_for(plan, scene: str, log: Callable[[str], None] | None = None) -> str:
    """The zoo's deploy stack of ``plan`` for ``scene``, checked; an error that says how to train it."""
    from adapt import zoo
    from detector.errors import ModelError

    name = zoo.matching(plan, scene, log)
    if name is None:
        want = zoo.stack_name(plan.name, scene)
        raise ModelError(f"--exposure needs the shipped stack {want} (not in the zoo, or trained on another "
                         f"world): rgbx zoo train {want}")
    return name


def run_exposure(plan, scene: str, out: Path, exposures: list[int], variants: list[str], buffer: int = 600,
                 split: str = "test", epochs: int | None = None, log: Callable[[str], None] = print,
                 progress=None, labels: tuple[str, ...] = ("gt",)) -> dict:
    """The learning curve of ``scene`` from the zoo's deploy stack of ``plan`` into ``out``:
    exposure-SCENE.json (saved after every row; a rerun keeps the rows it finds), curve-SCENE.png
    and table-SCENE.md."""
    from adapt import zoo
    from adapt.envinfo import environment
    from adapt.study.stages import plan_world
    from detector.checkpoint import load_models
    from adapt.study.exposure_plot import figure, table

    name = stack_for(plan, scene, log)
    out.mkdir(parents=True, exist_ok=True)
    world = plan_world(plan, out / "world", progress)
    base = load_models(zoo.materialize(name, out / "stacks" / name), "cpu")
    path = out / f"exposure-{scene}.json"
    done = []
    if path.is_file():
        old = json.loads(path.read_text())
        if (old.get("stack"), old.get("buffer"), old.get("split"), old.get("epochs")) == (name, buffer, split, epochs):
            done = old["rows"]
            log(f"{path}: keeping {len(done)} rows of an earlier run")
    env = environment()

    def save(result: dict) -> None:
        write_json(path, {"stack": name, "epochs": epochs, **result, "env": env}, indent=1)

    result = learning_curve(base, world, plan, scene, exposures, variants, buffer, split, epochs, log, done, save,
                            labels, models_dir=out / "stacks" / name)
    save(result)
    run = json.loads(path.read_text())
    figure([run], out / f"curve-{scene}.png")
    (out / f"table-{scene}.md").write_text(table([run]))
    return run
