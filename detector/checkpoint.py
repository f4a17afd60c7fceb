"""Self-describing model directories and single fusion-set files (safetensors, strict, atomic).

Layout of a model directory::

    MODELS/model.json                 format version, ModelConfig (preset, rgb/x branch, fusion,
                                      class names, fallback), scenes, list of bank sets
    MODELS/rgb.safetensors            RGB EfficientDet (backbone, BiFPN, own head)
    MODELS/x.safetensors              X EfficientDet
    MODELS/head.safetensors           fused head (class_net + box_net)
    MODELS/classifier.safetensors     scene classifier; classifier.json: in_features, scenes
    MODELS/sets/NAME.safetensors      one fusion set; NAME.json: channels, levels, FusionConfig,
                                      zero_rgb, xnorm_channels / headnorm_channels (a set with
                                      its own X and fused-head normalisation), meta (scene,
                                      version, parent, metrics, created)

Every file is written to a temporary name and renamed; model.json is written last, so a directory
with a model.json names only parts that are whole. One set can be added to a bank alone
(``save_set`` / ``load_set`` / ``add_set_file``).
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from detector.bank import check_set_name
from detector.config import FusionConfig, ModelConfig, from_dict, to_dict
from detector.errors import ModelError
from detector.fusion import FusionSet
from detector.model import RGBXDetector, resolve_device
from detector.files import atomic_write  # noqa: F401 - re-exported for callers of this module

FORMAT_VERSION = 1
PARTS = ("rgb", "x", "head", "classifier")  # model attribute == file stem


# ---- low-level helpers ------------------------------------------------------------------------


def _write_json(path: Path, obj: dict) -> None:
    atomic_write(path, lambda p: p.write_text(json.dumps(obj, indent=2, sort_keys=True)))


def _read_json(path: Path, kind: str) -> dict:
    if not path.is_file():
        raise ModelError(f"{path}: missing")
    try:
        obj = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(obj, dict) or obj.get("kind") != kind:
        raise ModelError(f"{path}: expected a {kind!r} file, found {obj.get('kind') if isinstance(obj, dict) else type(obj).__name__!r}")
    version = obj.get("format")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise ModelError(f"{path}: format version {version!r} is not supported by this rgbx (reads up to {FORMAT_VERSION})")
    return obj


def _state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous().clone() for k, v in module.state_dict().items()}


def _save_state(module: nn.Module, path: Path) -> None:
    state = _state(module)
    atomic_write(path, lambda p: save_file(state, str(p), metadata={"format": str(FORMAT_VERSION)}))


def _load_state(module: nn.Module, path: Path) -> None:
    """Strict load with a one-line ModelError naming the file and the first bad tensor."""
    if not path.is_file():
        raise ModelError(f"{path}: missing")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise ModelError(f"{path}: unreadable safetensors file ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if missing or unexpected:
        first = (missing or unexpected)[0]
        raise ModelError(f"{path}: does not fit ({len(missing)} missing, {len(unexpected)} unexpected tensors; first: {first})")
    for k, v in own.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise ModelError(f"{path}: tensor {k} has shape {tuple(state[k].shape)}, model needs {tuple(v.shape)}")
    module.load_state_dict(state, strict=True)


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ---- fusion-set files -------------------------------------------------------------------------
def _set_json(path: Path) -> Path:
    return path.with_suffix(".json")


def save_set(model: RGBXDetector, name: str, path: str | Path, meta: dict | None = None,
             as_name: str | None = None) -> str:
    """Write bank set ``name`` to ``path`` (NAME.safetensors, NAME.json beside); returns the
    safetensors file's sha256. ``meta`` (scene, version, parent, metrics, ...) is merged over the
    set's bank metadata; ``created`` is added when absent. ``as_name``: the name the file gives
    the set (a copy saved for another scene)."""
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ModelError(f"{path}: a fusion-set file must end in .safetensors")
    fs = model.bank[name]
    info = {**model.bank.meta.get(name, {}), **(meta or {})}
    info.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    _save_state(fs, path)
    sha = file_sha256(path)
    _write_json(_set_json(path), {
        "kind": "fusion_set", "format": FORMAT_VERSION, "name": as_name or name, "channels": fs.channels,
        "num_levels": fs.num_levels, "fusion": to_dict(fs.cfg), "zero_rgb": fs.zero_rgb,
        **({"xnorm_channels": fs.xnorm_channels} if fs.has_xnorm else {}),
        **({"headnorm_channels": fs.headnorm_channels} if fs.has_headnorm else {}), "sha256": sha, "meta": info,
    })
    return sha


def load_set(path: str | Path) -> tuple[FusionSet, dict]:
    """Read a fusion-set file -> (FusionSet on CPU, info: name, meta, sha256, ...)."""
    path = Path(path)
    info = _read_json(_set_json(path), "fusion_set")
    try:
        cfg = from_dict(FusionConfig, info["fusion"])
        chans = {}
        for key in ("xnorm_channels", "headnorm_channels"):
            c = chans[key] = info.get(key) or []
            if not isinstance(c, list) or not all(isinstance(n, int) and not isinstance(n, bool) and 0 < n < 100_000 for n in c):
                raise ModelError(f"{_set_json(path)}: {key} must be a list of channel counts")
        fs = FusionSet(int(info["channels"]), int(info["num_levels"]), cfg, zero_rgb=bool(info.get("zero_rgb", False)),
                       **chans)
    except KeyError as e:
        raise ModelError(f"{_set_json(path)}: missing field {e}") from None
    _load_state(fs, path)
    return fs, info


def add_set_file(model: RGBXDetector, path: str | Path, name: str | None = None, replace: bool = False) -> str:
    """Load a set file into the model's bank (under its own name unless ``name``); returns the name.
    A set of the wrong width or number of levels is refused before the bank changes; its block
    type may differ from the model's default (each set keeps its own FusionConfig)."""
    fs, info = load_set(path)
    name = check_set_name(name or info.get("name") or Path(path).stem)
    try:
        model.put_set(name, fs, info.get("meta", {}), replace=replace)
    except ModelError as e:
        raise ModelError(f"{path}: {e}") from None
    return name


# ---- whole model directories ------------------------------------------------------------------
def save_models(model: RGBXDetector, directory: str | Path) -> Path:
    """Write the whole model (all parts, every bank set) to ``directory``; model.json last."""
    d = Path(directory)
    for part in PARTS:
        _save_state(getattr(model, part), d / f"{part}.safetensors")
    _write_json(d / "classifier.json", {
        "kind": "classifier", "format": FORMAT_VERSION, "in_features": model.classifier.in_features,
        "scenes": list(model.scenes),
    })
    for name in model.sets:
        save_set(model, name, d / "sets" / f"{name}.safetensors")
    _write_json(d / "model.json", {
        "kind": "rgbx_model", "format": FORMAT_VERSION, "config": to_dict(model.config),
        "scenes": list(model.scenes), "sets": list(model.sets),
    })
    return d


def load_models(directory: str | Path, device: str | torch.device = "cpu") -> RGBXDetector:
    """Rebuild the model saved by ``save_models`` (strict), on ``device``, all parts frozen."""
    d = Path(directory)
    if not d.is_dir():
        raise ModelError(f"{d}: models directory not found")
    info = _read_json(d / "model.json", "rgbx_model")
    try:
        config = from_dict(ModelConfig, info["config"])
    except (KeyError, TypeError) as e:
        raise ModelError(f"{d / 'model.json'}: bad model config ({e})") from None
    cls_info = _read_json(d / "classifier.json", "classifier")
    model = RGBXDetector(config, scenes=list(cls_info.get("scenes", [])))
    if model.classifier.in_features != cls_info.get("in_features"):
        raise ModelError(f"{d / 'classifier.json'}: classifier input {cls_info.get('in_features')} does not fit "
                         f"the RGB backbone ({model.classifier.in_features})")
    for part in PARTS:
        _load_state(getattr(model, part), d / f"{part}.safetensors")
    for name in info.get("sets", []):
        path = d / "sets" / f"{name}.safetensors"
        if not path.is_file():
            raise ModelError(f"{path}: fusion set {name!r} listed in model.json is missing")
        add_set_file(model, path, name=name)
    model.set_trainable("none")
    return model.to(resolve_device(device))
