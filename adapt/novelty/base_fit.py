"""After the base stack is trained: the novelty monitor and the classifier replay set.

Both live in the models directory beside the detector, so a models directory is everything an
agent needs: ``monitor.json`` (+ arrays) is calibrated on known-scene validation frames, and
``replay.safetensors`` holds pooled RGB features of training/validation frames per scene, so the
first adaptation job can grow the classifier with replay even before the agent has driven
through any known scene.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

from adapt.novelty.monitor import MonitorConfig, NoveltyMonitor
from detector.data import PreparedSet, prepare, to_unit
from detector.errors import ModelError
from detector.model import RGBXDetector
from detector.files import atomic_write

REPLAY_FILE = "replay.safetensors"
MONITOR_NAME = "monitor"


@torch.no_grad()
def pooled_and_logits(model: RGBXDetector, ps: PreparedSet, batch_size: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Pooled RGB features (N, D) and classifier logits (N, S): RGB backbone only."""
    model.eval()
    pooled, logits = [], []
    for a in range(0, len(ps), batch_size):
        rgb = to_unit(ps.rgb[a:a + batch_size]).to(model.device)
        x = to_unit(ps.x[a:a + batch_size]).to(model.device)
        r, _ = model.inputs(rgb, x)
        p = model.pool(model.backbone("rgb", r), r)
        pooled.append(p.float().cpu().numpy())
        logits.append(model.classifier(p).float().cpu().numpy())
    return np.concatenate(pooled), np.concatenate(logits)


@dataclass
class Replay:
    """Pooled features of known scenes: ``train`` fits, ``val`` calibrates and gates."""

    scenes: list[str]
    train_pooled: np.ndarray
    train_scene: np.ndarray  # int index into scenes
    val_pooled: np.ndarray
    val_scene: np.ndarray

    def save(self, path: Path) -> None:
        arrays = {"train_pooled": self.train_pooled.astype(np.float16), "train_scene": self.train_scene.astype(np.int64),
                  "val_pooled": self.val_pooled.astype(np.float16), "val_scene": self.val_scene.astype(np.int64)}
        atomic_write(path, lambda tmp: save_file(arrays, str(tmp), metadata={"scenes": json.dumps(self.scenes)}))

    @classmethod
    def load(cls, path: Path) -> "Replay":
        if not path.is_file():
            raise ModelError(f"{path}: replay features missing (run `rgbx train base` or `rgbx monitor fit`)")
        from safetensors import safe_open

        with safe_open(str(path), "np") as f:
            scenes = json.loads(f.metadata()["scenes"])
        d = load_file(str(path))
        return cls(scenes, d["train_pooled"].astype(np.float32), d["train_scene"], d["val_pooled"].astype(np.float32),
                   d["val_scene"])


def _cap(idx: list[int], scenes: list[str | None], cap: int, seed: int) -> list[int]:
    """At most ``cap`` items per scene, seeded, in index order."""
    rng = np.random.default_rng(seed)
    out = []
    for s in dict.fromkeys(scenes[i] for i in idx):
        mine = [i for i in idx if scenes[i] == s]
        if len(mine) > cap:
            mine = sorted(rng.choice(mine, cap, replace=False).tolist())
        out += mine
    return sorted(out)


def model_monitor_config(model: RGBXDetector, config: MonitorConfig | None = None) -> MonitorConfig:
    """``config`` (default MonitorConfig()) with the feature scores reading the model's style
    statistics (L2-normalised) and image statistics (standardised) when it has them and no
    columns were chosen: they flag weather the last map misses (docs/design.md,
    docs/results/novelty-style.md)."""
    config = config or MonitorConfig()
    if config.columns is None and config.zscore_columns is None:
        if model.style_columns is not None:
            config = replace(config, columns=list(model.style_columns))
        if model.image_columns is not None:
            config = replace(config, zscore_columns=list(model.image_columns))
    return config


def monitor_splits(dataset, known: set[str]) -> tuple[list[int], list[int]]:
    """(train, val) indices of the known scenes the monitor fits and calibrates on; checked
    before a base stack trains too, so a folder without splits fails in a second, not after it."""
    train = list(dataset.indices(known, "train"))
    val = list(dataset.indices(known, "val"))
    if not train or not val:
        raise ModelError(f"{getattr(dataset, 'root', 'dataset')}: need train and val splits of the known scenes "
                         f"({', '.join(sorted(known))}) to fit the novelty monitor (render with --splits)")
    return train, val


def fit_base_monitor(model: RGBXDetector, models_dir: str | Path, dataset, config: MonitorConfig | None = None,
                     per_scene_cap: int = 300, seed: int = 0, progress=None) -> dict:
    """Fit + calibrate the monitor on the model's known scenes (train split fits, val split
    calibrates) and write ``monitor.json`` and ``replay.safetensors`` into ``models_dir``."""
    models_dir = Path(models_dir)
    known = set(model.scenes)
    if not known:
        raise ModelError("the model's classifier knows no scenes; train it first")
    scenes_of = [inf.scene for inf in dataset.infos]
    train, val = monitor_splits(dataset, known)
    train, val = _cap(train, scenes_of, per_scene_cap, seed), _cap(val, scenes_of, per_scene_cap, seed + 1)
    tp, tl = pooled_and_logits(model, prepare(dataset, train, model.image_size, progress))
    vp, vl = pooled_and_logits(model, prepare(dataset, val, model.image_size, progress))
    ty = np.asarray([model.scenes.index(scenes_of[i]) for i in train])
    vy = np.asarray([model.scenes.index(scenes_of[i]) for i in val])
    monitor = NoveltyMonitor(model_monitor_config(model, config), info={"scenes": list(model.scenes)})
    monitor.fit(logits=tl, features=tp, labels=ty)
    threshold = monitor.calibrate(logits=vl, features=vp)
    monitor.save(models_dir, MONITOR_NAME)
    Replay(list(model.scenes), tp, ty, vp, vy).save(models_dir / REPLAY_FILE)
    return {"score": monitor.config.score, "threshold": float(threshold), "train_frames": len(train),
            "val_frames": len(val), **{k: v for k, v in monitor.calibration_.items() if k != "frames"}}


def load_base_monitor(models_dir: str | Path) -> NoveltyMonitor:
    models_dir = Path(models_dir)
    if not (models_dir / f"{MONITOR_NAME}.json").is_file():
        raise ModelError(f"{models_dir}: no novelty monitor (monitor.json); run `rgbx monitor fit` or `rgbx train base`")
    return NoveltyMonitor.load(models_dir, MONITOR_NAME)


def monitor_evidence(model: RGBXDetector, dataset, novel: list[str] | None = None, split: str = "test",
                     per_scene_cap: int = 300, seed: int = 0, config: MonitorConfig | None = None) -> dict:
    """AUROC / FPR@95TPR of every novelty score: fitted on the known scenes' train split, scored
    on ``split`` frames of known scenes vs frames of ``novel`` scenes (default: every scene of
    the dataset the classifier does not know). Per novel scene and pooled over them."""
    from adapt.novelty.monitor import compare_scores

    config = model_monitor_config(model, config)
    known = list(model.scenes)
    scenes_of = [inf.scene for inf in dataset.infos]
    novel = [s for s in dataset.scenes if s not in known] if novel is None else list(novel)
    if not novel:
        raise ModelError("no novel scene to evaluate against: the classifier knows every scene of the dataset")
    bad = [s for s in novel if s in known or s not in dataset.scenes]
    if bad:
        raise ModelError(f"scene {bad[0]!r} is not a novel scene of this dataset (known: {', '.join(known)}; "
                         f"dataset: {', '.join(dataset.scenes)})")

    def feats(idx):
        return pooled_and_logits(model, prepare(dataset, _cap(idx, scenes_of, per_scene_cap, seed), model.image_size))

    train = dataset.indices(set(known), "train") or dataset.indices(set(known))
    test_known = dataset.indices(set(known), split)
    if not test_known:
        raise ModelError(f"dataset has no {split!r} frames of the known scenes")
    tp, tl = feats(train)
    ty = np.asarray([known.index(scenes_of[i]) for i in _cap(train, scenes_of, per_scene_cap, seed)])
    kp, kl = feats(test_known)
    out: dict = {"known": known, "split": split, "per_scene": {}}
    pooled_p, pooled_l = [], []
    for s in novel:
        idx = dataset.indices({s}, split) or dataset.indices({s})
        p, lg = feats(idx)
        pooled_p.append(p)
        pooled_l.append(lg)
        out["per_scene"][s] = compare_scores(train_logits=tl, train_features=tp, train_labels=ty, known_logits=kl,
                                             known_features=kp, novel_logits=lg, novel_features=p, config=config)
    out["all"] = compare_scores(train_logits=tl, train_features=tp, train_labels=ty, known_logits=kl,
                                known_features=kp, novel_logits=np.concatenate(pooled_l),
                                novel_features=np.concatenate(pooled_p), config=config)
    return out
