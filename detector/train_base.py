"""The whole base stack in one call: both single-modal detectors, the agnostic set, the
x-adapter control, one set per (non-excluded) scene and the scene classifier, written as a
self-describing model directory (detector/checkpoint.py).

Every stage leaves its result under ``OUT/stages/`` (weights + metrics JSON, and the per-epoch
training checkpoint while it runs), so a rerun skips finished stages and resumes the running one.
The dataset is passed in (a ``scenarios.dataset.PairDataset``): ``detector`` reads no file
formats itself; ``rgbx train base`` opens ``--data`` with the readers.
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from detector.bank import AGNOSTIC, X_ADAPTER
from detector.cache import FeatureCache
from detector.checkpoint import add_set_file, save_models, save_set
from detector.config import TrainConfig, get_preset, to_dict
from detector.data import prepare
from detector.errors import ModelError
from detector.fusion import BLOCKS
from detector.loop import Progress
from detector.model import HEAD_SOURCES, RGBXDetector, resolve_device
from detector.train_classifier import train_classifier
from detector.train_detector import train_detector
from detector.train_fusion import holdout_split, scene_split, train_fusion_set
from detector.files import atomic_write, write_json

Stage = Callable[[str, str], None]  # (stage name, "start" | "done" | "cached")


def _json_write(path: Path, obj) -> None:
    write_json(path, obj, indent=2, sort_keys=True, default=str)


def _save_part(module: torch.nn.Module, path: Path) -> None:
    state = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    atomic_write(path, lambda tmp: save_file(state, str(tmp)))


def _load_part(module: torch.nn.Module, path: Path) -> None:
    state = load_file(str(path))
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ModelError(f"{path}: stage weights do not fit this run ({str(e).splitlines()[0]})") from None


def _width(path: Path, key: str) -> int:
    """Input width of a saved linear layer, read without loading the tensors."""
    with safe_open(str(path), "pt") as f:
        return f.get_slice(key).get_shape()[1]


def split_indices(dataset, scenes: set[str], seed: int, val_fraction: float = 0.15) -> tuple[list[int], list[int]]:
    """(train, val) indices of ``scenes``: the dataset's train/val splits when present, else a
    seeded hold-out of whichever items exist (train split, or everything)."""
    train = dataset.indices(scenes, "train")
    val = dataset.indices(scenes, "val")
    if not train:
        train = dataset.indices(scenes, None)
    if not val:
        tr, va = holdout_split(len(train), val_fraction, seed)
        train, val = [train[i] for i in tr], [train[i] for i in va]
    if not train or not val:
        raise ModelError(f"too few samples of scenes {sorted(scenes)} to train and validate ({len(train)} / {len(val)})")
    return train, val


def _cached_stage(summary: dict, note: Stage, key: str, label: str, done: Path, weights: Path,
                  load: Callable[[], None], train: Callable[[], dict]) -> None:
    """Load stage ``key`` when its files are complete, else train it (``train`` saves its
    weights) and write its metrics last, so a crash mid-stage retrains only that stage."""
    if done.is_file() and weights.is_file():
        load()
        summary["stages"][key] = json.loads(done.read_text())
        note(label, "cached")
        return
    note(label, "start")
    metrics = train()
    _json_write(done, metrics)
    summary["stages"][key] = metrics
    note(label, "done")


def _scenes_of(data, exclude_scene: str | None) -> list[str]:
    """The scenes the stack trains on, checked before anything is written."""
    all_scenes = list(data.scenes)
    if not all_scenes:
        raise ModelError("dataset has no scene labels: the scene classifier and per-scene sets need them")
    if exclude_scene is not None and exclude_scene not in all_scenes:
        raise ModelError(f"--exclude-scene {exclude_scene!r} is not a scene of the dataset ({', '.join(all_scenes)})")
    scenes = [s for s in all_scenes if s != exclude_scene]
    if not scenes:
        raise ModelError("no scene left to train on after --exclude-scene")
    return scenes


def _check_settings(out: Path, settings_path: Path, settings: dict) -> None:
    """A rerun must be the same run: other settings, or a finished model directory, are refused."""
    if settings_path.is_file():
        old = json.loads(settings_path.read_text())
        if old != settings:
            diff = sorted(k for k in settings if old.get(k) != settings[k])
            raise ModelError(f"{out}: holds a base run with other settings ({', '.join(diff)}); use another --out")
    elif (out / "model.json").exists():
        raise ModelError(f"{out}: already holds a model directory; use another --out")


def _train_detectors(model, prepared: dict, stages: Path, det_cfg, dev, prog, cached) -> None:
    """Stages 1 and 2: the single-modal detectors on the decoded images."""
    for modality in ("rgb", "x"):
        weights, branch = stages / f"{modality}.safetensors", getattr(model, modality)

        def fit_detector(modality=modality, branch=branch, weights=weights) -> dict:
            metrics = train_detector(model, modality, prepared["train"], prepared["val"], det_cfg, out_dir=stages,
                                     device=str(dev), progress=prog)
            _save_part(branch, weights)
            return metrics

        cached(modality, f"{modality} detector", stages / f"{modality}.json", weights,
               lambda branch=branch, weights=weights: _load_part(branch, weights), fit_detector)


def _feature_caches(model, prepared: dict, stages: Path, note: Stage, prog) -> dict:
    """The frozen features of both splits (derived from the final branches), cached on disk."""
    caches = {}
    for split, ps in prepared.items():
        path = stages / f"cache_{split}"
        if (path / "cache.json").is_file():
            caches[split] = FeatureCache.load(path, mmap=False)
        if split in caches and caches[split].data["pooled"].shape[1] != model.pooled_dim:
            note(f"cache {split}", "stale (other frame vector), rebuilding")
            del caches[split]
        if split not in caches:
            note(f"cache {split}", "start")
            caches[split] = FeatureCache.build(model, ps, progress=prog)
            caches[split].save(path)
    return caches


def _train_sets(model, caches: dict, scenes: list[str], stages: Path, set_cfg, seed: int, prog, cached) -> None:
    """Stages 3..: agnostic, the x-adapter control and one set per scene (from agnostic)."""
    plan = [(AGNOSTIC, None, None), (X_ADAPTER, None, None)] + [(s, s, AGNOSTIC) for s in scenes]
    for name, scene, init in plan:
        weights = stages / "sets" / f"{name}.safetensors"
        head_file = stages / "sets" / f"{name}.head.safetensors"  # a trained head moves with its set

        def load_set(name=name, weights=weights, head_file=head_file) -> None:
            add_set_file(model, weights, name=name, replace=name in model.sets)
            if head_file.is_file():
                _load_part(model.head, head_file)

        def fit_set(name=name, scene=scene, init=init, weights=weights, head_file=head_file) -> dict:
            tr = caches["train"] if scene is None else scene_split(caches["train"], scene)
            va_idx = caches["val"].indices({scene}) if scene is not None else list(range(len(caches["val"])))
            if va_idx:
                va = caches["val"].subset(va_idx)
            else:  # a scene absent from validation: hold part of its training items out
                a, b = holdout_split(len(tr), 0.2, seed)
                tr, va = tr.subset(a), tr.subset(b)
            (stages / "sets").mkdir(exist_ok=True)
            metrics = train_fusion_set(model, name, tr, va, init_from=init, cfg=set_cfg, progress=prog,
                                       checkpoint=stages / "sets" / f"{name}.ckpt")
            model.bank.meta[name] = {"scene": scene, "version": 1, "parent": init,
                                     "metrics": {"val_map50": metrics["best_map50"]}}
            save_set(model, name, weights)
            if metrics.get("trained_head"):
                _save_part(model.head, head_file)
            return metrics

        cached(f"set:{name}", f"set {name}", stages / "sets" / f"{name}.done.json", weights, load_set, fit_set)


def _train_classifier_stage(model, caches: dict, stages: Path, cls_cfg, prog, note: Stage, cached) -> None:
    """The scene classifier on the cached pooled RGB features (retrained when their width changed)."""
    weights, done = stages / "classifier.safetensors", stages / "classifier.json"
    if done.is_file() and weights.is_file() and _width(weights, "linear.weight") != model.pooled_dim:
        note("classifier", "stale (other frame vector), retraining")
        done.unlink()

    def fit_classifier() -> dict:
        metrics = train_classifier(model, caches["train"].pooled(), caches["train"].scenes, cls_cfg,
                                   val_pooled=caches["val"].pooled(), val_labels=caches["val"].scenes, progress=prog)
        _save_part(model.classifier, weights)
        return metrics

    cached("classifier", "classifier", done, weights, lambda: _load_part(model.classifier, weights), fit_classifier)


def train_base(data, out: str | Path, preset: str = "tiny", exclude_scene: str | None = None,
               fusion: str = "cbam", head: str = "x", device: str = "auto",
               progress: Progress | None = None, stage: Stage | None = None,
               max_epochs: int | None = None, seed: int = 0) -> dict:
    """Train the base stack on ``data`` (a PairDataset with ``scene`` per item; ``train``/``val``
    splits used when present) and write the model directory ``out``. Returns the summary that
    is also written to ``OUT/train_base.json`` (per-stage metrics, settings, seconds).

    ``max_epochs`` caps the detector and fusion-set stages (tests); ``exclude_scene`` leaves one scene out entirely
    (leave-one-scene-out base models)."""
    t_start = time.perf_counter()
    # ---- validate everything before anything is written
    p = get_preset(preset)
    if fusion not in BLOCKS:
        raise ModelError(f"unknown fusion block {fusion!r}; known: {', '.join(BLOCKS)}")
    if head not in HEAD_SOURCES:
        raise ModelError(f"unknown head choice {head!r}; known: {', '.join(HEAD_SOURCES)}")
    scenes = _scenes_of(data, exclude_scene)
    dev = resolve_device(device)
    train_idx, val_idx = split_indices(data, set(scenes), seed)
    caps = {} if max_epochs is None else {"max_epochs": max_epochs}
    det_cfg = replace(p.train, seed=seed, **caps)
    set_cfg = replace(p.fusion_train, seed=seed, **caps)
    # the classifier is a linear layer on cached features (milliseconds per epoch): never capped
    cls_cfg = TrainConfig(lr=1e-2, batch_size=64, warmup_steps=0, max_epochs=100, patience=10, seed=seed)
    settings = {"preset": preset, "exclude_scene": exclude_scene, "fusion": fusion, "head": head, "seed": seed,
                "scenes": scenes, "class_names": list(data.class_names), "max_epochs": max_epochs,
                "train_images": len(train_idx), "val_images": len(val_idx)}
    out = Path(out)
    stages = out / "stages"
    settings_path = stages / "settings.json"
    _check_settings(out, settings_path, settings)
    # decoding every image first also validates them: a corrupt pair fails before any write
    prepared = {"train": prepare(data, train_idx, p.branch.image_size), "val": prepare(data, val_idx, p.branch.image_size)}
    stages.mkdir(parents=True, exist_ok=True)
    _json_write(settings_path, settings)

    def note(name: str, what: str) -> None:
        if stage is not None:
            stage(name, what)

    torch.manual_seed(seed)
    np.random.seed(seed)
    model = RGBXDetector.from_preset(p, list(data.class_names), scenes=scenes,
                                     fusion=replace(p.fusion, block=fusion, head=head)).to(dev)
    summary: dict = {"settings": settings, "stages": {}}
    prog = progress

    def cached(*args) -> None:
        _cached_stage(summary, note, *args)

    # ---- 1, 2: single-modal detectors
    _train_detectors(model, prepared, stages, det_cfg, dev, prog, cached)
    model.sync_head()
    model.to(dev)

    # ---- caches of frozen features (derived from the final branches)
    caches = _feature_caches(model, prepared, stages, note, prog)
    prepared.clear()  # the decoded images: the sets and the classifier train on the caches

    # ---- 3..: fusion sets: agnostic, x-adapter control, one per scene (init from agnostic)
    _train_sets(model, caches, scenes, stages, set_cfg, seed, prog, cached)

    # ---- classifier on cached pooled RGB features
    _train_classifier_stage(model, caches, stages, cls_cfg, prog, note, cached)

    model.set_trainable("none")
    save_models(model.cpu(), out)
    summary["parameters"] = model.parameter_counts()
    summary["seconds"] = round(time.perf_counter() - t_start, 2)
    summary["configs"] = {"detector": to_dict(det_cfg), "fusion": to_dict(set_cfg), "classifier": to_dict(cls_cfg)}
    _json_write(out / "train_base.json", summary)
    return summary
