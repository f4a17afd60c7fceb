"""Single-modal EfficientDet branches built from effdet configs (no weight downloads by default)."""
from __future__ import annotations

from pathlib import Path

import torch
from effdet import EfficientDet, get_efficientdet_config
from effdet.config import set_config_writeable, set_config_readonly

from detector.config import BranchConfig
from detector.errors import ModelError


def effdet_config(cfg: BranchConfig):
    """The effdet (OmegaConf) config for a BranchConfig: named config plus our overrides."""
    try:
        ec = get_efficientdet_config(cfg.effdet_name)
    except Exception:
        raise ModelError(f"unknown effdet config {cfg.effdet_name!r}") from None
    set_config_writeable(ec)
    if cfg.backbone:
        ec.backbone_name = cfg.backbone
    ec.image_size = (cfg.image_size, cfg.image_size)
    ec.num_classes = cfg.num_classes
    args = dict(ec.backbone_args or {})
    if cfg.in_chans != 3:
        args["in_chans"] = cfg.in_chans
    if cfg.drop_path_rate is not None:
        args["drop_path_rate"] = cfg.drop_path_rate
    ec.backbone_args = args
    ec.norm_kwargs = dict(eps=0.001, momentum=cfg.bn_momentum)
    for key in ("fpn_channels", "fpn_cell_repeats", "box_class_repeats"):
        value = getattr(cfg, key)
        if value is not None:
            setattr(ec, key, value)
    set_config_readonly(ec)
    return ec


def build_branch(cfg: BranchConfig, checkpoint: str | Path | None = None) -> EfficientDet:
    """An EfficientDet for one modality, random init unless ``checkpoint`` (a local file) is given.

    A checkpoint may be an effdet/timm state dict (``.pth``/``.safetensors``, optionally under a
    ``state_dict``/``model`` key); heads whose class count differs are re-initialised, every
    other tensor must match (strict).
    """
    model = EfficientDet(effdet_config(cfg), pretrained_backbone=False)
    if checkpoint is not None:
        load_branch_weights(model, checkpoint)
    return model


def _read_state(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ModelError(f"{path}: checkpoint not found")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state = torch.load(str(path), map_location="cpu", weights_only=True)
    for key in ("state_dict_ema", "state_dict", "model"):
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
            break
    return {k.removeprefix("module.").removeprefix("model."): v for k, v in state.items()}


def load_branch_weights(model: EfficientDet, path: str | Path) -> None:
    """Load a local checkpoint strictly, except class-head outputs when the class count differs."""
    path = Path(path)
    state = _read_state(path)
    own = model.state_dict()
    skipped = []
    for key in list(state):
        if key.startswith("class_net.predict") and key in own and state[key].shape != own[key].shape:
            skipped.append(key)
            state[key] = own[key]
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or wrong:
        first = (missing or unexpected or wrong)[0]
        raise ModelError(
            f"{path}: checkpoint does not fit this branch ({len(missing)} missing, {len(unexpected)} "
            f"unexpected, {len(wrong)} wrong-shape tensors; first: {first})"
        )
    model.load_state_dict(state, strict=True)
