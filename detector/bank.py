"""The module bank: named fusion sets and per-frame routing of a batch through them."""
from __future__ import annotations

import copy
import re

import torch
from torch import nn

from detector.config import FusionConfig
from detector.errors import ModelError
from detector.fusion import FusionSet

AGNOSTIC = "agnostic"  # the fallback set, trained on every scene
X_ADAPTER = "x-adapter"  # the control: a set trained with the RGB input zeroed
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")  # fullmatch: "$" would accept a trailing newline


def check_set_name(name: str) -> str:
    """Set names double as file names: letters, digits, '-' and '_' only."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ModelError(f"invalid fusion set name {name!r} (letters, digits, '-', '_'; at most 64)")
    return name


class ModuleBank(nn.Module):
    """``sets``: nn.ModuleDict name -> FusionSet, plus per-set metadata (scene, version, ...)."""

    def __init__(self, channels: int, num_levels: int, cfg: FusionConfig):
        super().__init__()
        self.channels = channels
        self.num_levels = num_levels
        self.cfg = cfg
        self.sets = nn.ModuleDict()
        self.meta: dict[str, dict] = {}

    def names(self) -> list[str]:
        return list(self.sets.keys())

    def __contains__(self, name: str) -> bool:
        return name in self.sets

    def __getitem__(self, name: str) -> FusionSet:
        if name not in self.sets:
            raise ModelError(f"unknown fusion set {name!r}; bank has: {', '.join(self.sets) or '(none)'}")
        return self.sets[name]

    def new_set(self, zero_rgb: bool = False, cfg: FusionConfig | None = None) -> FusionSet:
        return FusionSet(self.channels, self.num_levels, cfg or self.cfg, zero_rgb=zero_rgb)

    def add(self, name: str, fusion_set: FusionSet, meta: dict | None = None, replace: bool = False) -> FusionSet:
        check_set_name(name)
        if name in self.sets and not replace:
            raise ModelError(f"fusion set {name!r} already in the bank")
        if fusion_set.channels != self.channels or fusion_set.num_levels != self.num_levels:
            raise ModelError(
                f"fusion set {name!r} has {fusion_set.channels} channels x {fusion_set.num_levels} levels; "
                f"this model needs {self.channels} x {self.num_levels}"
            )
        self.sets[name] = fusion_set
        self.meta[name] = dict(meta or {})
        return fusion_set

    def copy_of(self, name: str) -> FusionSet:
        return copy.deepcopy(self[name])

    def remove(self, name: str) -> None:
        self[name]
        del self.sets[name]
        self.meta.pop(name, None)

    def run(self, rgb: list[torch.Tensor], x: list[torch.Tensor], set_names: list[str]) -> list[torch.Tensor]:
        """Per-frame routing: frames are grouped by set name, each group runs its set, and the
        fused maps go back in input order. rgb/x: num_levels maps (B, C, H_l, W_l)."""
        batch = rgb[0].shape[0]
        if len(set_names) != batch:
            raise ModelError(f"{len(set_names)} set names for a batch of {batch} frames")
        groups: dict[str, list[int]] = {}
        for i, name in enumerate(set_names):
            groups.setdefault(name, []).append(i)
        for name in groups:
            self[name]  # unknown name -> ModelError before any compute
        # cached features may be float16; the sets compute in their own dtype (autocast still applies)
        dtype = next(self[set_names[0]].parameters()).dtype
        rgb = [r.to(dtype) for r in rgb]
        x = [m.to(dtype) for m in x]
        if len(groups) == 1:
            return self[set_names[0]](rgb, x)
        out = [r.new_empty(r.shape) for r in x]
        for name, idx in groups.items():
            index = torch.tensor(idx, device=rgb[0].device)
            fused = self[name]([r.index_select(0, index) for r in rgb], [m.index_select(0, index) for m in x])
            for level, f in enumerate(fused):
                out[level].index_copy_(0, index, f.to(out[level].dtype))
        return out
