"""Fusion blocks (CBAM, ECA, shuffle attention) and fusion sets (one block per BiFPN level).

Every block maps (rgb: B,C,H,W ; x: B,C,H,W) -> B,C,H,W: it concatenates the two modalities'
BiFPN maps (RGB channels first), re-weights the 2C channels with an attention operator and a
1x1 conv brings them back to C channels so the frozen single-modal head can decode them.
The channel weights of the last forward stay readable as ``block.last_channel_attention``
(B, 2C; first C = RGB, last C = X) for the paper's per-channel attention plot.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from detector.config import FusionConfig
from detector.errors import ModelError


class _FusionBlock(nn.Module):
    """Shared part: concat, attention (subclass), 1x1 conv 2C -> C."""

    def __init__(self, channels: int, cfg: FusionConfig):
        super().__init__()
        self.channels = channels
        self.conv = nn.Conv2d(2 * channels, channels, kernel_size=1, bias=True)
        self.last_channel_attention: torch.Tensor | None = None

    def attend(self, f: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def zero_attention(self) -> None:
        """Make every attention mask exactly 0.5 (used by the x-passthrough init)."""
        raise NotImplementedError

    def forward(self, rgb: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.attend(torch.cat([rgb, x], dim=1)))


class CBAMBlock(_FusionBlock):
    """CBAM fusion in the paper's order: channel attention -> spatial attention -> 1x1 conv.

    F' = Mc(F) * F, F'' = Ms(F') * F', out = conv1x1(F''), with
    Mc = sigmoid(MLP(avgpool F) + MLP(maxpool F)) (shared MLP, hidden 2C / reduction) and
    Ms = sigmoid(conv7x7([mean_c F'; max_c F'])).  (The paper's public code puts the 1x1 conv
    between the two attentions; we follow the paper's text.)
    """

    def __init__(self, channels: int, cfg: FusionConfig):
        super().__init__(channels, cfg)
        c2 = 2 * channels
        hidden = max(c2 // cfg.reduction, 1)
        self.mlp = nn.Sequential(nn.Linear(c2, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, c2))
        k = cfg.spatial_kernel
        self.spatial = nn.Conv2d(2, 1, kernel_size=k, padding=k // 2, bias=True)

    def channel_attention(self, f: torch.Tensor) -> torch.Tensor:
        """Mc(F): (B, 2C) weights in (0, 1)."""
        return torch.sigmoid(self.mlp(f.mean(dim=(2, 3))) + self.mlp(f.amax(dim=(2, 3))))

    def spatial_attention(self, f: torch.Tensor) -> torch.Tensor:
        """Ms(F): (B, 1, H, W) weights in (0, 1)."""
        pooled = torch.cat([f.mean(dim=1, keepdim=True), f.amax(dim=1, keepdim=True)], dim=1)
        return torch.sigmoid(self.spatial(pooled))

    def attend(self, f: torch.Tensor) -> torch.Tensor:
        mc = self.channel_attention(f)
        self.last_channel_attention = mc.detach()
        f = f * mc[:, :, None, None]
        return f * self.spatial_attention(f)

    def zero_attention(self) -> None:
        # MLP output 0 for both poolings -> sigmoid(0 + 0) = 0.5; spatial conv 0 -> 0.5.
        for p in (*self.mlp[2].parameters(), *self.spatial.parameters()):
            nn.init.zeros_(p)


class ECABlock(_FusionBlock):
    """ECA (Wang et al. 2020): 1D conv over the avg-pooled channel descriptor, adaptive kernel."""

    def __init__(self, channels: int, cfg: FusionConfig):
        super().__init__(channels, cfg)
        t = int(abs(math.log2(2 * channels) / cfg.eca_gamma + cfg.eca_b / cfg.eca_gamma))
        k = t if t % 2 else t + 1
        self.kernel_size = k
        self.eca = nn.Conv1d(1, 1, kernel_size=k, padding=k // 2, bias=False)

    def attend(self, f: torch.Tensor) -> torch.Tensor:
        w = torch.sigmoid(self.eca(f.mean(dim=(2, 3)).unsqueeze(1)).squeeze(1))
        self.last_channel_attention = w.detach()
        return f * w[:, :, None, None]

    def zero_attention(self) -> None:
        nn.init.zeros_(self.eca.weight)


class ShuffleBlock(_FusionBlock):
    """Shuffle attention (SA-Net, Zhang & Yang 2021): per group, half the channels get channel
    attention (avg pool -> affine -> sigmoid), half spatial attention (GroupNorm -> affine ->
    sigmoid), then a channel shuffle mixes the groups.

    ``last_channel_attention`` is the spatial mean of the mask each input channel received.
    """

    def __init__(self, channels: int, cfg: FusionConfig):
        super().__init__(channels, cfg)
        c2 = 2 * channels
        if c2 % (2 * cfg.groups):
            raise ModelError(f"shuffle attention: 2C={c2} channels not divisible by 2*groups={2 * cfg.groups}")
        self.groups = cfg.groups
        half = c2 // (2 * cfg.groups)
        self.cweight = nn.Parameter(torch.zeros(1, half, 1, 1))
        self.cbias = nn.Parameter(torch.ones(1, half, 1, 1))
        self.sweight = nn.Parameter(torch.zeros(1, half, 1, 1))
        self.sbias = nn.Parameter(torch.ones(1, half, 1, 1))
        self.gn = nn.GroupNorm(half, half)

    def attend(self, f: torch.Tensor) -> torch.Tensor:
        b, c, h, w = f.shape
        g = f.reshape(b * self.groups, c // self.groups, h, w)
        x0, x1 = g.chunk(2, dim=1)
        m0 = torch.sigmoid(self.cweight * x0.mean(dim=(2, 3), keepdim=True) + self.cbias)
        m1 = torch.sigmoid(self.sweight * self.gn(x1) + self.sbias)
        mask = torch.cat([m0.expand_as(x0), m1], dim=1).reshape(b, c, h, w)
        self.last_channel_attention = mask.mean(dim=(2, 3)).detach()
        out = f * mask
        # channel shuffle with 2 groups (as SA-Net)
        return out.reshape(b, 2, c // 2, h, w).transpose(1, 2).reshape(b, c, h, w)

    def zero_attention(self) -> None:
        for p in (self.cweight, self.cbias, self.sweight, self.sbias):
            nn.init.zeros_(p)


BLOCKS: dict[str, type[_FusionBlock]] = {"cbam": CBAMBlock, "eca": ECABlock, "shuffle": ShuffleBlock}


def _init_default(block: _FusionBlock) -> None:
    """PyTorch's own init (what the constructors already did)."""


@torch.no_grad()
def _init_x_passthrough(block: _FusionBlock) -> None:
    """Masks exactly 0.5 and a 1x1 conv that picks the X channels back out: out == x at init."""
    block.zero_attention()
    c = block.channels
    # Probe where channel i holds the value i+1 to find where each input channel lands after the
    # attention (the shuffle block permutes channels); an all-ones probe gives the mask scale.
    shape = (1, 2 * c, 2, 2)
    probe = torch.arange(1, 2 * c + 1, dtype=torch.float32).reshape(1, 2 * c, 1, 1).expand(shape).contiguous()
    was = block.training
    block.eval()
    out = block.attend(probe)[0, :, 0, 0]
    scale = block.attend(torch.ones(shape))[0, :, 0, 0]
    block.train(was)
    weight = torch.zeros_like(block.conv.weight)
    for j, (v, s) in enumerate(zip(out.tolist(), scale.tolist())):
        src = round(v / s) - 1  # input channel now at position j
        if src >= c:
            weight[src - c, j, 0, 0] = 1.0 / s
    block.conv.weight.copy_(weight)
    block.conv.bias.zero_()
    block.last_channel_attention = None


CONV_INITS = {"default": _init_default, "x-passthrough": _init_x_passthrough}


def build_block(channels: int, cfg: FusionConfig) -> _FusionBlock:
    if cfg.block not in BLOCKS:
        raise ModelError(f"unknown fusion block {cfg.block!r}; known: {', '.join(BLOCKS)}")
    if cfg.conv_init not in CONV_INITS:
        raise ModelError(f"unknown fusion conv_init {cfg.conv_init!r}; known: {', '.join(CONV_INITS)}")
    block = BLOCKS[cfg.block](channels, cfg)
    CONV_INITS[cfg.conv_init](block)
    return block


class FusionSet(nn.ModuleList):
    """One fusion block per BiFPN level (P3..P7): the unit the module bank stores and trains.

    ``zero_rgb`` marks the x-adapter control: the RGB input is replaced by zeros, so whatever the
    set learns is an adapter in front of the head, not fusion.

    ``xnorm_channels``: a scene module may carry its own X-branch normalisation, the affine
    weight and bias of every BatchNorm layer of the X backbone and BiFPN (one entry per layer,
    its channel count), kept as buffers ``xnorm_w{i}`` / ``xnorm_b{i}``. Frames routed to such a
    set get X features computed with them (``RGBXDetector.x_maps``): the deficit of a scene the
    X detector never saw lives in its features, and its normalisation is a small part of it.

    ``headnorm_channels``: with it, the same for the fused head's BatchNorm layers (buffers
    ``headnorm_w{i}`` / ``headnorm_b{i}``), which decode only this set's frames
    (``RGBXDetector.head_outputs``). The X normalisation is fitted through the X head, of which
    the fused head is a copy: a set carries what was fitted, the head's part too.
    """

    def __init__(self, channels: int, num_levels: int, cfg: FusionConfig, zero_rgb: bool = False,
                 xnorm_channels: list[int] | None = None, headnorm_channels: list[int] | None = None):
        super().__init__([build_block(channels, cfg) for _ in range(num_levels)])
        self.channels = channels
        self.num_levels = num_levels
        self.cfg = cfg
        self.zero_rgb = zero_rgb
        self.xnorm_channels = [int(c) for c in (xnorm_channels or [])]
        self.headnorm_channels = [int(c) for c in (headnorm_channels or [])]
        for prefix, chans in (("xnorm", self.xnorm_channels), ("headnorm", self.headnorm_channels)):
            for i, c in enumerate(chans):  # buffers, not modules: iterating the set yields its blocks only
                self.register_buffer(f"{prefix}_w{i}", torch.ones(c))
                self.register_buffer(f"{prefix}_b{i}", torch.zeros(c))

    @property
    def has_xnorm(self) -> bool:
        return bool(self.xnorm_channels)

    @property
    def has_headnorm(self) -> bool:
        return bool(self.headnorm_channels)

    def xnorm(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight, bias) per X BatchNorm layer ([] for a set without its own X normalisation)."""
        return [(getattr(self, f"xnorm_w{i}"), getattr(self, f"xnorm_b{i}")) for i in range(len(self.xnorm_channels))]

    def headnorm(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight, bias) per fused-head BatchNorm layer ([] for a set without its own)."""
        return [(getattr(self, f"headnorm_w{i}"), getattr(self, f"headnorm_b{i}"))
                for i in range(len(self.headnorm_channels))]

    def with_xnorm(self, pairs: list[tuple[torch.Tensor, torch.Tensor]],
                   head: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> "FusionSet":
        """A copy of this set carrying ``pairs`` as its X normalisation and ``head`` (if given)
        as its fused head's; whatever normalisation the set carried before is not kept."""
        head = head or []
        out = FusionSet(self.channels, self.num_levels, self.cfg, self.zero_rgb, [int(w.numel()) for w, _ in pairs],
                        [int(w.numel()) for w, _ in head])
        state = {k: v for k, v in self.state_dict().items() if not k.startswith(("xnorm_", "headnorm_"))}
        for prefix, ps in (("xnorm", pairs), ("headnorm", head)):
            state |= {f"{prefix}_w{i}": w.detach().clone() for i, (w, _) in enumerate(ps)}
            state |= {f"{prefix}_b{i}": b.detach().clone() for i, (_, b) in enumerate(ps)}
        out.load_state_dict(state, strict=True)
        return out.to(next(self.parameters()).device)

    def xnorm_values(self) -> int:
        """Numbers the X and head normalisations add to the set's size (its parameters are
        counted apart)."""
        return 2 * sum(self.xnorm_channels) + 2 * sum(self.headnorm_channels)

    def forward(self, rgb: list[torch.Tensor], x: list[torch.Tensor]) -> list[torch.Tensor]:
        """rgb, x: lists of num_levels maps (B, C, H_l, W_l) -> list of fused maps, same shapes."""
        if len(rgb) != self.num_levels or len(x) != self.num_levels:
            raise ModelError(f"fusion set expects {self.num_levels} levels, got {len(rgb)} RGB and {len(x)} X maps")
        if self.zero_rgb:
            rgb = [torch.zeros_like(r) for r in rgb]
        return [block(r, xx) for block, r, xx in zip(self, rgb, x)]

    def num_parameters(self) -> int:
        return count_parameters(self)

    def channel_attention(self) -> list[torch.Tensor | None]:
        """Per level, the (B, 2C) channel weights of the last forward (first C = RGB)."""
        return [b.last_channel_attention for b in self]


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
