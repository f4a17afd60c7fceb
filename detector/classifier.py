"""Scene classifier: pooled RGB backbone features -> linear -> softmax over scene names.

It takes the pooled features (not images) so it trains on a cache of pooled features, and it
grows by one scene at a time without touching the rows it already has.
"""
from __future__ import annotations

import torch
from torch import nn

from detector.errors import ModelError


class SceneClassifier(nn.Module):
    """``forward(pooled: (B, D)) -> logits (B, S)``; ``scenes[i]`` names logit i."""

    def __init__(self, in_features: int, scenes: list[str]):
        super().__init__()
        if len(set(scenes)) != len(scenes):
            raise ModelError(f"scene classifier: duplicate scene names in {scenes}")
        self.in_features = in_features
        self.scenes = list(scenes)
        self.linear = nn.Linear(in_features, max(len(scenes), 1))

    @property
    def num_scenes(self) -> int:
        return len(self.scenes)

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        if pooled.ndim != 2 or pooled.shape[1] != self.in_features:
            raise ModelError(f"scene classifier expects pooled features (B, {self.in_features}), got {tuple(pooled.shape)}")
        return self.linear(pooled.to(self.linear.weight.dtype))[:, : self.num_scenes]  # fp16 caches welcome

    def probs(self, pooled: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.forward(pooled), dim=1)

    @torch.no_grad()
    def grow(self, name: str) -> None:
        """Add one scene: a new output row, old rows (weights and bias) copied bit for bit.

        The new row starts at zero weight and the mean old bias, so existing logits are unchanged
        and the new scene starts neither favoured nor impossible. Optimisers built before
        ``grow`` hold the old parameters: build them after.
        """
        if name in self.scenes:
            raise ModelError(f"scene classifier already has scene {name!r}")
        old = self.linear
        if not self.scenes:  # placeholder row of an empty classifier
            self.scenes.append(name)
            return
        new = nn.Linear(self.in_features, self.num_scenes + 1).to(old.weight.device, old.weight.dtype)
        new.weight.zero_()
        new.weight[: self.num_scenes].copy_(old.weight[: self.num_scenes])
        new.bias[: self.num_scenes].copy_(old.bias[: self.num_scenes])
        new.bias[self.num_scenes] = old.bias[: self.num_scenes].mean()
        new.weight.requires_grad_(old.weight.requires_grad)
        new.bias.requires_grad_(old.bias.requires_grad)
        self.linear = new
        self.scenes.append(name)
