"""Typed model configs and the preset table; saved as JSON beside every checkpoint."""
from __future__ import annotations

import dataclasses
import json
import math
import reprlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from detector.errors import ModelError
from detector.files import write_json

CONFIG_VERSION = 1


@dataclass
class BranchConfig:
    """One single-modal EfficientDet: an effdet config name with the parts we override."""

    effdet_name: str = "efficientdet_d0"
    backbone: str | None = "mobilenetv3_small_100"  # None keeps the effdet config's own backbone
    image_size: int = 128
    num_classes: int = 3
    in_chans: int = 3
    # effdet's BiFPN/head BN momentum is 0.01: too slow for short CPU runs to settle.
    bn_momentum: float = 0.1
    fpn_channels: int | None = None  # None keeps the effdet config's width
    fpn_cell_repeats: int | None = None
    box_class_repeats: int | None = None
    drop_path_rate: float | None = None

    def __post_init__(self):
        # bounds, so a hand-edited model.json fails with a line instead of deep inside effdet
        for key, lo, hi in (("image_size", 32, 4096), ("num_classes", 1, 1000), ("in_chans", 1, 16)):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ModelError(f"BranchConfig: {key} must be a whole number in {lo}..{hi}, got {v!r}")


@dataclass
class FusionConfig:
    """A fusion set: one attention block per BiFPN level, and which head decodes fused features."""

    block: str = "cbam"  # cbam | eca | shuffle (registry in detector/fusion.py)
    head: str = "x"  # x | rgb | trained
    reduction: int = 16
    spatial_kernel: int = 7
    groups: int = 8  # shuffle attention (SA-Net) groups; 2C must be divisible by 2 * groups
    eca_gamma: int = 2  # ECA adaptive kernel k = odd(|log2(2C) / gamma + b / gamma|)
    eca_b: int = 1
    # 1x1 output conv init: "default" (PyTorch) or "x-passthrough" (starts as the X features, so a
    # fresh set in front of the X head begins at the X detector's accuracy instead of at noise).
    conv_init: str = "default"


@dataclass
class ModelConfig:
    """The whole RGB-X detector: what model.json stores (beside the per-part state dicts)."""

    preset: str
    rgb: BranchConfig
    x: BranchConfig
    fusion: FusionConfig
    class_names: list[str]
    fallback: str = "agnostic"  # the set used when the classifier is not confident
    # Top-k candidates before NMS: effdet's default 5000 made NMS cost more than the whole fused
    # network on one CPU thread at 128 px; 1000 is torchvision RetinaNet's k.
    max_detection_points: int = 1000
    # The frame vector (classifier input, novelty features) appends the per-channel mean and std
    # of the first ``style_maps`` RGB backbone maps to the pooled last map: weather and light
    # change early-layer statistics ("style") far more than the detection-tuned last map, which
    # left fog, snow and overcast unflagged. 0 = the last map only (older models).
    style_maps: int = 0
    # ...and then ``IMAGE_STATS`` statistics of the RGB image itself (detector/frame_stats.py):
    # they flag a fog the backbone never saw, which the style statistics put inside snow.
    # False = no image statistics (older models).
    image_stats: bool = False


@dataclass
class TrainConfig:
    """Optimisation settings shared by detector, fusion-set and classifier training."""

    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-3
    warmup_steps: int = 50
    max_epochs: int = 60
    patience: int = 4  # scored epochs without val mAP gain before early stopping
    min_delta: float = 0.002
    # Score every N-th epoch and the last; the best scored epoch is kept. A fit run for a fixed
    # number of epochs sets N to that number: one score, the last epoch kept.
    eval_every: int = 1
    seed: int = 0
    num_workers: int = 0
    # At most this many batches an epoch (each epoch's shuffled order, cut): a fit's cost then
    # stops growing with a large buffer. None: every batch.
    max_batches: int | None = None


@dataclass
class Preset:
    """A named size of the whole stack: both branches share it."""

    name: str
    branch: BranchConfig
    fusion: FusionConfig = field(default_factory=FusionConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    fusion_train: TrainConfig = field(default_factory=lambda: TrainConfig(lr=1e-3, max_epochs=30, patience=4))
    style_maps: int = 2  # see ModelConfig.style_maps
    image_stats: bool = True  # see ModelConfig.image_stats


PRESETS: dict[str, Preset] = {
    # Tests: small enough to train inside the test suite on 2 cores.
    "tiny": Preset(
        "tiny",
        BranchConfig(image_size=128, fpn_channels=32, fpn_cell_repeats=2, box_class_repeats=2),
        train=TrainConfig(max_epochs=15, patience=3),
        fusion_train=TrainConfig(lr=2e-3, max_epochs=10, patience=3),
    ),
    # CPU default: the setting measured on this machine (docs/design.md).
    # Patience 6: with 4 the RGB detector stopped early on the noisy 225-image validation split,
    # and fusion measured on it measured little RGB.
    "demo": Preset("demo", BranchConfig(image_size=128), train=TrainConfig(patience=6),
                   fusion_train=TrainConfig(lr=1e-3, max_epochs=40, patience=8)),
    # The paper's code: EfficientDet v2 dt at 768 px (GPU).
    "paper": Preset(
        "paper",
        BranchConfig(effdet_name="efficientdetv2_dt", backbone=None, image_size=768, bn_momentum=0.01),
        train=TrainConfig(lr=1e-3, max_epochs=300, patience=10),
        fusion_train=TrainConfig(lr=1e-3, max_epochs=50, patience=10),
    ),
}


def get_preset(name: str) -> Preset:
    """The preset by name, as a fresh copy (callers may change it)."""
    if name not in PRESETS:
        raise ModelError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return _from_dict(Preset, to_dict(PRESETS[name]))


_CONFIG_TYPES = {"BranchConfig": BranchConfig, "FusionConfig": FusionConfig, "TrainConfig": TrainConfig}


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def _from_dict(cls: type, data: dict) -> Any:
    """Rebuild a (nested) config dataclass, refusing unknown keys so old/new files fail loudly."""
    if not isinstance(data, dict):
        raise ModelError(f"{cls.__name__}: expected an object, got {type(data).__name__}")
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ModelError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    kwargs = {}
    for key, value in data.items():
        ftype = names[key].type
        sub = _CONFIG_TYPES.get(
            ftype if isinstance(ftype, str) else getattr(ftype, "__name__", "")
        )
        kwargs[key] = _from_dict(sub, value) if sub is not None else _typed(cls, key, ftype, value)
    return cls(**kwargs)


_SCALARS = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,)}


def _typed(cls: type, key: str, ftype: Any, value: Any) -> Any:
    """``value`` if it has the field's plain scalar type (``int``, ``float | None``, ...); other
    annotations pass as they are."""
    name = ftype if isinstance(ftype, str) else getattr(ftype, "__name__", "")
    optional = name.endswith(" | None")
    want = _SCALARS.get(name.removesuffix(" | None"))
    if want is None or (optional and value is None):
        return value
    ok = isinstance(value, want) and (bool in want or not isinstance(value, bool))
    if isinstance(value, float) and not math.isfinite(value):
        ok = False
    if not ok:
        raise ModelError(f"{cls.__name__}: {key} must be {name}, got {reprlib.repr(value)}")
    return value


def from_dict(cls: type, data: dict) -> Any:
    return _from_dict(cls, data)


def save_json(obj: Any, path: str | Path, kind: str) -> None:
    """Write a config as JSON with a kind and version tag, atomically (temp file + rename)."""
    path = Path(path)
    payload = {"kind": kind, "version": CONFIG_VERSION, "config": to_dict(obj) if dataclasses.is_dataclass(obj) else obj}
    write_json(path, payload, indent=2, sort_keys=True)


def load_json(path: str | Path, kind: str, cls: type | None = None) -> Any:
    """Read a config written by save_json; a wrong kind or a newer version is a ModelError."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: config file missing")
    try:
        payload = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ModelError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if payload.get("kind") != kind:
        raise ModelError(f"{path}: expected a {kind!r} config, found {payload.get('kind')!r}")
    if int(payload.get("version", 0)) > CONFIG_VERSION:
        raise ModelError(f"{path}: config version {payload.get('version')} is newer than this rgbx ({CONFIG_VERSION})")
    cfg = payload["config"]
    return _from_dict(cls, cfg) if cls is not None else cfg
