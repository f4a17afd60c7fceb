"""RGBXDetector: two frozen single-modal EfficientDets, a bank of fusion sets, one head, a scene
classifier, and per-frame routing between the sets.

Data flow of one frame (fusion modes)::

    rgb -> RGB backbone -> (pooled maps -> classifier -> scene probs -> route -> set name)
                        -> RGB BiFPN --\
    x   -> X backbone   -> X BiFPN  ----> fusion set[name] (5 levels) -> head -> decode

The RGB backbone runs once per frame and serves both the classifier and the detector.

Inputs: ``rgb`` float (B, 3, H, W) in [0, 1] (RGB order), ``x`` float (B, 1, H, W) or (B, H, W)
in [0, 1]; uint8 tensors are accepted and divided by 255; ``to_batch`` turns uint8 numpy
arrays (as in ``scenarios.sample.Sample``) into these. H = W = the branch image size (resize
before; boxes come back in input pixels, or original pixels via ``img_scale``).
Normalisation lives here: ImageNet mean/std for RGB, mean 0.5 / std 0.25 for X; the numbers are
``detector.data.NORMALISATION``, the same table the single-modal training batches use, so a branch
sees identical inputs in training and in this model. Callers holding batches that are already
normalised (``detector.data.make_batch``) pass ``normalized=True``.

X branch input: the X image is repeated to the X branch's ``in_chans`` (3 by default), so any
RGB/COCO effdet checkpoint loads strictly into the X branch, as the paper initialised its thermal
detector; ``in_chans=1`` in the X BranchConfig feeds the single channel as is.
"""
from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass

import numpy as np
import torch
from effdet.anchors import Anchors
from effdet.bench import _batch_detection, _post_process
from torch import nn

from detector.bank import AGNOSTIC, X_ADAPTER, ModuleBank
from detector.branch import build_branch
from detector.classifier import SceneClassifier
from detector.config import FusionConfig, ModelConfig, Preset, get_preset
from detector.data import NORMALISATION
from detector.errors import ModelError
from detector.frame_stats import IMAGE_STATS, image_statistics, style_statistics
from detector.fusion import FusionSet, count_parameters

RGB_MEAN, RGB_STD = NORMALISATION["rgb"]
(X_MEAN,), (X_STD,) = NORMALISATION["x"]

HEAD_SOURCES = {"x": "x", "rgb": "rgb", "trained": "x"}  # FusionConfig.head -> branch copied
FUSION_MODES = ("agnostic", "adaptive", "x-adapter")  # plus "fixed:NAME"
SINGLE_MODES = ("rgb", "x")
LATE = "late"  # both single-modal detectors, their boxes fused without training (detector/late.py)
MODES = SINGLE_MODES + FUSION_MODES + (LATE,)


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """"auto" -> CUDA when available else CPU; "cpu"; "cuda" (ModelError when absent)."""
    name = str(device)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ModelError(f"device {name!r} requested but CUDA is not available")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ModelError(f"unknown device {name!r} (auto, cpu, cuda)") from None


@dataclass
class Features:
    """Frozen features of a batch: what a fusion-set cache stores.

    rgb, x: num_levels BiFPN maps each (B, C, H_l, W_l); pooled: (B, D) the frame vector of
    ``RGBXDetector.pool`` (the classifier's and the novelty monitor's input).
    """

    rgb: list[torch.Tensor]
    x: list[torch.Tensor]
    pooled: torch.Tensor

    def __len__(self) -> int:
        return self.pooled.shape[0]

    def index(self, idx) -> "Features":
        """Frames ``idx`` (list/tensor of ints, or a slice)."""
        if not isinstance(idx, slice):
            idx = torch.as_tensor(idx, dtype=torch.long, device=self.pooled.device)
        return Features([m[idx] for m in self.rgb], [m[idx] for m in self.x], self.pooled[idx])

    def to(self, device=None, dtype=None) -> "Features":
        def mv(t):
            return t.to(device=device, dtype=dtype if dtype is not None else t.dtype)

        return Features([mv(m) for m in self.rgb], [mv(m) for m in self.x], mv(self.pooled))

    def detach(self) -> "Features":
        return Features([m.detach() for m in self.rgb], [m.detach() for m in self.x], self.pooled.detach())

    @staticmethod
    def cat(parts: list["Features"]) -> "Features":
        levels = len(parts[0].rgb)
        return Features(
            [torch.cat([p.rgb[l] for p in parts]) for l in range(levels)],
            [torch.cat([p.x[l] for p in parts]) for l in range(levels)],
            torch.cat([p.pooled for p in parts]),
        )


@dataclass
class Detections:
    """One frame: boxes (N, 4) float32 xyxy pixels, scores (N,) float32, classes (N,) int64 0-based."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)


@dataclass
class FrameOutput:
    """predict() result for one frame. scene_probs[i] is the probability of ``scenes[i]``;
    ``set_name`` is the fusion set used (None for the single-modal modes)."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    scene_probs: np.ndarray
    scenes: list[str]
    set_name: str | None
    pooled: np.ndarray
    mode: str

    @property
    def scene(self) -> str | None:
        """The classifier's top scene (None when it knows no scene)."""
        return self.scenes[int(self.scene_probs.argmax())] if self.scenes else None

    def scene_prob_dict(self) -> dict[str, float]:
        return {s: float(p) for s, p in zip(self.scenes, self.scene_probs)}


def _bn_of(*modules: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    return [m for part in modules for m in part.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def _pairs(layers) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(b.weight.detach().clone(), b.bias.detach().clone()) for b in layers]


def _check_pairs(layers, pairs: list[tuple[torch.Tensor, torch.Tensor]], what: str) -> None:
    if [b.num_features for b in layers] != [int(w.numel()) for w, _ in pairs]:
        raise ModelError(f"{what} has {len(pairs)} layers that do not match this model's {len(layers)}")


def _per_owner(owners: list[str | None], run) -> list[torch.Tensor]:
    """``run(owner, index)`` -> a list of per-frame tensors for the frames of ``index`` (None:
    every frame), once per owner among ``owners`` (one per frame); stitched back in frame order."""
    groups: dict[str | None, list[int]] = {}
    for i, o in enumerate(owners):
        groups.setdefault(o, []).append(i)
    if len(groups) == 1:
        return run(owners[0], None)
    out: list[torch.Tensor] = []
    for owner, idx in groups.items():
        index = torch.tensor(idx)
        parts = run(owner, index)
        if not out:
            out = [p.new_empty((len(owners), *p.shape[1:])) for p in parts]
        for o, p in zip(out, parts):
            o.index_copy_(0, index.to(p.device), p)
    return out


@contextlib.contextmanager
def _swapped(layers, pairs: list[tuple[torch.Tensor, torch.Tensor]], what: str):
    """BatchNorm ``layers`` with the affine ``pairs`` in place (nothing for no pairs), restored on exit."""
    if not pairs:
        yield
        return
    _check_pairs(layers, pairs, what)
    saved = _pairs(layers)
    with torch.no_grad():
        for b, (w, bias) in zip(layers, pairs):
            b.weight.copy_(w)
            b.bias.copy_(bias)
    try:
        yield
    finally:
        with torch.no_grad():
            for b, (w, bias) in zip(layers, saved):
                b.weight.copy_(w)
                b.bias.copy_(bias)


class FusedHead(nn.Module):
    """The class net + box net that decodes fused maps: ``forward(maps) -> (class_out, box_out)``."""

    def __init__(self, class_net: nn.Module, box_net: nn.Module):
        super().__init__()
        self.class_net = class_net
        self.box_net = box_net

    def forward(self, maps: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        return self.class_net(maps), self.box_net(maps)


def to_batch(rgb: np.ndarray | list, x: np.ndarray | list, device: str | torch.device = "cpu"):
    """uint8 arrays -> model inputs. rgb: (H, W, 3) or (B, H, W, 3) or a list of (H, W, 3);
    x: (H, W) or (B, H, W) or a list. Returns (rgb (B, 3, H, W), x (B, 1, H, W)) float in [0, 1]."""
    rgb = np.stack(rgb) if isinstance(rgb, (list, tuple)) else np.asarray(rgb)
    x = np.stack(x) if isinstance(x, (list, tuple)) else np.asarray(x)
    if rgb.ndim == 3:
        rgb = rgb[None]
    if x.ndim == 2:
        x = x[None]
    if x.ndim == 4 and x.shape[-1] == 1:
        x = x[..., 0]
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or x.ndim != 3 or rgb.shape[:3] != x.shape:
        raise ModelError(f"to_batch: rgb {rgb.shape} and x {x.shape} are not matching (B,H,W,3)/(B,H,W) arrays")
    r = torch.from_numpy(np.ascontiguousarray(rgb)).to(device).permute(0, 3, 1, 2).float().div_(255.0)
    t = torch.from_numpy(np.ascontiguousarray(x)).to(device)[:, None].float().div_(255.0)
    return r, t


def preset_config(preset: str | Preset, class_names: list[str], fusion: FusionConfig | None = None,
                  image_size: int | None = None, x_in_chans: int = 3) -> ModelConfig:
    """The ModelConfig a named preset builds (without building the model: a stale check compares it)."""
    p = get_preset(preset) if isinstance(preset, str) else copy.deepcopy(preset)
    rgb = copy.deepcopy(p.branch)
    rgb.num_classes = len(class_names)
    if image_size is not None:
        rgb.image_size = image_size
    x = copy.deepcopy(rgb)
    x.in_chans = x_in_chans
    return ModelConfig(p.name, rgb, x, fusion or p.fusion, list(class_names), style_maps=p.style_maps,
                       image_stats=p.image_stats)


class RGBXDetector(nn.Module):
    """Scene-adaptive RGB-X detector (see module docstring for the data flow).

    Parts: ``rgb`` and ``x`` (effdet EfficientDet, each with its own head, used by modes "rgb"
    and "x"), ``head`` (FusedHead copied from a branch per FusionConfig.head), ``bank``
    (ModuleBank of FusionSets), ``classifier`` (SceneClassifier), ``anchors`` (effdet Anchors).
    Everything starts frozen (``set_trainable("none")``); pick what trains with set_trainable.

    With FusionConfig.head == "trained" there is ONE trainable head shared by all sets: training
    a later set changes the head the earlier sets were trained with (fine for the paper's
    agnostic-only ablation; the product default is the frozen X head).
    """

    def __init__(
        self,
        config: ModelConfig,
        scenes: list[str] | None = None,
        rgb_checkpoint=None,
        x_checkpoint=None,
    ):
        super().__init__()
        rc, xc = config.rgb, config.x
        if config.fusion.head not in HEAD_SOURCES:
            raise ModelError(f"unknown head choice {config.fusion.head!r}; known: {', '.join(HEAD_SOURCES)}")
        for key in ("image_size", "num_classes"):
            if getattr(rc, key) != getattr(xc, key):
                raise ModelError(f"RGB and X branches differ in {key}: {getattr(rc, key)} vs {getattr(xc, key)}")
        if rc.in_chans != 3 or xc.in_chans not in (1, 3):
            raise ModelError(f"branch in_chans must be 3 for RGB and 1 or 3 for X, got {rc.in_chans}/{xc.in_chans}")
        if len(config.class_names) != rc.num_classes:
            raise ModelError(f"{len(config.class_names)} class names for {rc.num_classes} detector classes")
        self.config = config
        self.rgb = build_branch(rc, rgb_checkpoint)
        self.x = build_branch(xc, x_checkpoint)
        ec = self.rgb.config
        if ec.fpn_channels != self.x.config.fpn_channels or ec.num_levels != self.x.config.num_levels:
            raise ModelError("RGB and X branches must have the same BiFPN width and number of levels")
        self.head = FusedHead(nn.Identity(), nn.Identity())
        self.sync_head()
        self.bank = ModuleBank(ec.fpn_channels, ec.num_levels, config.fusion)
        chans = self.rgb.backbone.feature_info.channels()
        if not 0 <= config.style_maps <= len(chans):
            raise ModelError(f"style_maps must be in 0..{len(chans)} (the RGB backbone has {len(chans)} maps), "
                             f"got {config.style_maps}")
        width = self._style_stop() + (IMAGE_STATS if config.image_stats else 0)
        self.classifier = SceneClassifier(width, list(scenes or []))
        self.anchors = Anchors.from_config(self.x.config)
        self.register_buffer("rgb_mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(RGB_STD).view(1, 3, 1, 1), persistent=False)
        self._trainable = "none"
        self.set_trainable("none")

    @classmethod
    def from_preset(
        cls,
        preset: str | Preset,
        class_names: list[str],
        scenes: list[str] | None = None,
        fusion: FusionConfig | None = None,
        image_size: int | None = None,
        x_in_chans: int = 3,
    ) -> "RGBXDetector":
        """A fresh (random-init) model of a named preset; class count from ``class_names``."""
        return cls(preset_config(preset, class_names, fusion, image_size, x_in_chans), scenes)

    # ---- properties -------------------------------------------------------------------------
    @property
    def class_names(self) -> list[str]:
        return self.config.class_names

    @property
    def scenes(self) -> list[str]:
        return self.classifier.scenes

    @property
    def sets(self) -> list[str]:
        return self.bank.names()

    @property
    def image_size(self) -> int:
        return self.config.rgb.image_size

    @property
    def channels(self) -> int:
        return self.bank.channels

    @property
    def num_levels(self) -> int:
        return self.bank.num_levels

    @property
    def pooled_dim(self) -> int:
        return self.classifier.in_features

    @property
    def device(self) -> torch.device:
        return self.rgb_mean.device

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part (the paper's Table 2 rows), fusion per set."""
        counts = {
            "backbones": count_parameters(self.rgb.backbone) + count_parameters(self.x.backbone),
            "bifpns": count_parameters(self.rgb.fpn) + count_parameters(self.x.fpn),
            "head": count_parameters(self.head),
            "classifier": count_parameters(self.classifier),
        }
        counts.update({f"set:{n}": count_parameters(s) for n, s in self.bank.sets.items()})
        return counts

    # ---- head -------------------------------------------------------------------------------
    def sync_head(self) -> None:
        """(Re)copy the fused head from its source branch (FusionConfig.head). Call after the
        single-modal detectors were trained: sets trained before that were trained against the
        old head."""
        src = getattr(self, HEAD_SOURCES[self.config.fusion.head])
        device = next(src.parameters()).device
        self.head = FusedHead(copy.deepcopy(src.class_net), copy.deepcopy(src.box_net)).to(device)
        if hasattr(self, "_trainable"):
            self._apply_trainable()

    # ---- inputs -----------------------------------------------------------------------------
    def _check(self, img: torch.Tensor, channels: tuple[int, ...], what: str) -> torch.Tensor:
        if img.dtype == torch.uint8:
            img = img.float() / 255.0
        if img.ndim == 3 and channels == (1,):
            img = img[:, None]
        s = self.image_size
        if img.ndim != 4 or img.shape[1] not in channels or tuple(img.shape[2:]) != (s, s):
            raise ModelError(f"{what} input must be (B, {channels[0]}, {s}, {s}), got {tuple(img.shape)}")
        return img.to(self.device)

    def normalize_rgb(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> ImageNet-normalised."""
        return (self._check(rgb, (3,), "RGB") - self.rgb_mean) / self.rgb_std

    def normalize_x(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) or (B, H, W) in [0, 1] -> normalised, repeated to the X branch's in_chans."""
        x = (self._check(x, (1,), "X") - X_MEAN) / X_STD
        return x.expand(-1, self.config.x.in_chans, -1, -1).contiguous() if self.config.x.in_chans > 1 else x

    # ---- features ---------------------------------------------------------------------------
    def backbone(self, branch: str, img: torch.Tensor) -> list[torch.Tensor]:
        """Normalised input -> the branch backbone's feature maps (levels 3..5)."""
        return getattr(self, branch).backbone(img)

    def bifpn(self, branch: str, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """Backbone maps -> num_levels BiFPN maps. Passes a copy: effdet's BiFpn appends to its input."""
        return getattr(self, branch).fpn(list(feats))

    def pool(self, feats: list[torch.Tensor], rgb: torch.Tensor | None = None) -> torch.Tensor:
        """The frame vector (B, D) of the classifier and the novelty monitor: global average of
        the last backbone map, then per-channel mean and std of the first ``style_maps`` maps,
        then the image statistics of ``rgb`` (the NORMALISED RGB input the maps came from; needed
        when ModelConfig.image_stats). ``style_columns``/``image_columns`` say where they sit."""
        parts = [feats[-1].mean(dim=(2, 3))] + style_statistics(feats[: self.config.style_maps])
        if self.config.image_stats:
            if rgb is None:
                raise ModelError("this model's frame vector holds image statistics: pass the RGB input to pool()")
            parts.append(image_statistics(rgb * self.rgb_std + self.rgb_mean).to(parts[0].dtype))
        return torch.cat(parts, 1)

    def _style_stop(self) -> int:
        """End of the style statistics in the pooled vector: last map's channels + mean and std
        of each of the first ``style_maps`` maps."""
        chans = self.rgb.backbone.feature_info.channels()
        return chans[-1] + 2 * sum(chans[: self.config.style_maps])

    @property
    def style_columns(self) -> tuple[int, int] | None:
        """[start, stop) of the style statistics in the pooled vector (None without them)."""
        start, stop = self.rgb.backbone.feature_info.channels()[-1], self._style_stop()
        return (start, stop) if stop > start else None

    @property
    def image_columns(self) -> tuple[int, int] | None:
        """[start, stop) of the image statistics in the pooled vector (None without them)."""
        return (self.pooled_dim - IMAGE_STATS, self.pooled_dim) if self.config.image_stats else None

    def inputs(self, rgb: torch.Tensor, x: torch.Tensor, normalized: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Branch inputs: normalise [0, 1] images, or only check shapes of normalised ones."""
        if not normalized:
            return self.normalize_rgb(rgb), self.normalize_x(x)
        s, xc = self.image_size, self.config.x.in_chans
        if x.ndim == 4 and x.shape[1] == 1 and xc > 1:
            x = x.expand(-1, xc, -1, -1).contiguous()
        for t, c, what in ((rgb, 3, "RGB"), (x, xc, "X")):
            if t.ndim != 4 or tuple(t.shape[1:]) != (c, s, s):
                raise ModelError(f"normalised {what} input must be (B, {c}, {s}, {s}), got {tuple(t.shape)}")
        return rgb.to(self.device), x.to(self.device)

    def frozen_features(self, rgb: torch.Tensor, x: torch.Tensor, normalized: bool = False,
                        x_set: str | None = None) -> Features:
        """rgb (B, 3, H, W), x (B, 1, H, W) in [0, 1] (or normalised, see ``inputs``) -> Features
        (5 + 5 BiFPN maps (B, C, H_l, W_l), pooled (B, D)). One RGB backbone pass serves both
        the classifier and the detector. ``x_set``: the X maps as frames routed to that set see
        them (its own X normalisation, when it has one)."""
        r, t = self.inputs(rgb, x, normalized)
        rb = self.backbone("rgb", r)
        names = None if x_set is None else [x_set] * r.shape[0]
        return Features(self.bifpn("rgb", rb), self.x_maps(t, names), self.pool(rb, r))

    # ---- per-set X normalisation ------------------------------------------------------------
    def x_norm_layers(self) -> list[nn.modules.batchnorm._BatchNorm]:
        """The BatchNorm layers of the X backbone and BiFPN, in module order: what a set's X
        normalisation replaces (FusionSet.xnorm_channels)."""
        return _bn_of(self.x.backbone, self.x.fpn)

    def x_norm_pairs(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The X branch's current (weight, bias) per layer of ``x_norm_layers`` (copies)."""
        return _pairs(self.x_norm_layers())

    def x_head_norm_layers(self) -> list[nn.modules.batchnorm._BatchNorm]:
        """The BatchNorm layers of the X branch's own head (class net, then box net)."""
        return _bn_of(self.x.class_net, self.x.box_net)

    def head_norm_layers(self) -> list[nn.modules.batchnorm._BatchNorm]:
        """The fused head's BatchNorm layers, in the order of ``x_head_norm_layers``: what a set's
        head normalisation replaces (FusionSet.headnorm_channels)."""
        return _bn_of(self.head.class_net, self.head.box_net)

    @property
    def head_is_x(self) -> bool:
        """The fused head is a copy of the X head (FusionConfig.head "x"): what the X head's
        normalisation learns carries over to it."""
        return self.config.fusion.head == "x"

    @contextlib.contextmanager
    def _x_norm_of(self, set_name: str | None):
        """The X branch with set ``set_name``'s normalisation swapped in (nothing for None or a
        set without one); restored on exit. It changes the branch in place: one caller at a time
        (the agent and its inline job take turns; a worker holds its own model)."""
        fs = None if set_name is None else self.bank[set_name]
        with _swapped(self.x_norm_layers(), fs.xnorm() if fs is not None else [], f"set {set_name!r}: its X normalisation"):
            yield

    @contextlib.contextmanager
    def _head_norm_of(self, set_name: str | None):
        """The fused head with set ``set_name``'s head normalisation swapped in (as _x_norm_of)."""
        fs = None if set_name is None else self.bank[set_name]
        with _swapped(self.head_norm_layers(), fs.headnorm() if fs is not None else [],
                      f"set {set_name!r}: its head normalisation"):
            yield

    def x_maps(self, t: torch.Tensor, set_names: list[str | None] | None = None) -> list[torch.Tensor]:
        """Normalised X input -> X BiFPN maps; frames routed to a set with its own X
        normalisation (``set_names``, one per frame) get maps computed with it."""
        owners = [n if n is not None and n in self.bank and self.bank[n].has_xnorm else None
                  for n in (set_names or [None] * t.shape[0])]

        def run(owner: str | None, index: torch.Tensor | None) -> list[torch.Tensor]:
            with self._x_norm_of(owner):
                return self.bifpn("x", self.backbone("x", t if index is None else t.index_select(0, index.to(t.device))))

        return _per_owner(owners, run)

    # ---- classifier and routing -------------------------------------------------------------
    def classify(self, pooled: torch.Tensor) -> torch.Tensor:
        """pooled (B, D) -> scene probabilities (B, S), columns in ``self.scenes`` order."""
        return self.classifier.probs(pooled)

    def route(self, probs: torch.Tensor, mode: str = "adaptive", min_confidence: float = 0.5) -> list[str]:
        """Per-frame set names. mode "adaptive": the top scene's set when its probability is at
        least ``min_confidence`` and the bank has a set of that name, else the fallback set;
        "agnostic"; "x-adapter"; "fixed:NAME". probs: (B, S) (only "adaptive" reads values; the
        other modes use it for the batch size). Unknown set -> ModelError."""
        batch = probs.shape[0]
        fallback = self.config.fallback
        if mode == "adaptive":
            if fallback not in self.bank:
                raise ModelError(f"adaptive routing needs the fallback set {fallback!r}; bank has: {', '.join(self.sets) or '(none)'}")
            if not self.scenes:
                return [fallback] * batch
            conf, top = probs.max(dim=1)
            names = []
            for c, t in zip(conf.tolist(), top.tolist()):
                scene = self.scenes[t]
                names.append(scene if c >= min_confidence and scene in self.bank else fallback)
            return names
        if mode == "agnostic":
            name = AGNOSTIC
        elif mode == X_ADAPTER:
            name = X_ADAPTER
        elif mode.startswith("fixed:"):
            name = mode[len("fixed:"):]
        else:
            raise ModelError(f"unknown routing mode {mode!r}; known: agnostic, adaptive, x-adapter, fixed:NAME")
        self.bank[name]
        return [name] * batch

    def fuse(self, features: Features, set_names: list[str]) -> list[torch.Tensor]:
        """Features + one set name per frame -> num_levels fused maps (B, C, H_l, W_l), in input
        order; a mixed batch is split by set name and each group runs its own set."""
        return self.bank.run(features.rgb, features.x, set_names)

    @torch.no_grad()
    def channel_attention(self, features: Features, set_name: str) -> np.ndarray:
        """Channel weights set ``set_name`` gives these frames: (num_levels, B, 2C) in (0, 1),
        columns [:C] the RGB channels and [C:] the X channels (the paper's attention plot; the
        plot normalises them, e.g. divides by the per-level maximum)."""
        fs = self.bank[set_name]
        fs(features.rgb, features.x)
        return np.stack([a.float().cpu().numpy() for a in fs.channel_attention()])

    # ---- head and decoding ------------------------------------------------------------------
    def head_outputs(self, fused: list[torch.Tensor], set_names: list[str | None] | None = None
                     ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Fused maps -> (class_out, box_out): per level (B, A*num_classes, H_l, W_l), (B, A*4, H_l, W_l).
        Frames fused by a set with its own head normalisation (``set_names``, one per frame) are
        decoded with it."""
        owners = [n if n is not None and n in self.bank and self.bank[n].has_headnorm else None
                  for n in (set_names or [None] * fused[0].shape[0])]

        def run(owner: str | None, index: torch.Tensor | None) -> list[torch.Tensor]:
            maps = fused if index is None else [m.index_select(0, index.to(m.device)) for m in fused]
            c, b = self._head_with(owner, maps)
            return [*c, *b]

        out = _per_owner(owners, run)
        return out[:len(fused)], out[len(fused):]

    def _head_with(self, set_name: str | None, fused: list[torch.Tensor]):
        """The fused head with set ``set_name``'s head normalisation, if it has one, passed in
        as parameters (torch.func.functional_call): nothing is changed in place, so a set trains
        through it and its gradients see the values its forward used."""
        fs = None if set_name is None else self.bank[set_name]
        if fs is None or not fs.has_headnorm:
            return self.head(fused)
        # named_modules walks class net then box net: the order of head_norm_layers
        named = [(n, m) for n, m in self.head.named_modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        _check_pairs([m for _, m in named], fs.headnorm(), f"set {set_name!r}: its head normalisation")
        params = {}
        for (n, _), (w, b) in zip(named, fs.headnorm()):
            params[f"{n}.weight"], params[f"{n}.bias"] = w, b
        return torch.func.functional_call(self.head, params, (fused,), strict=False)

    def branch_outputs(self, branch: str, maps: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """A branch's own head on its BiFPN maps (single-modal modes)."""
        b = getattr(self, branch)
        return b.class_net(maps), b.box_net(maps)

    @torch.no_grad()
    def decode(self, class_out, box_out, img_scale: torch.Tensor | None = None,
               max_detection_points: int | None = None) -> list[Detections]:
        """Head outputs -> per-frame Detections via effdet's top-k (``max_detection_points``,
        default ModelConfig's) + NMS, at most max_det_per_image per frame, all scores kept. Boxes are
        xyxy in input pixels, clipped to the image; with
        ``img_scale`` (B,) they are multiplied by it (original pixels = input / resize factor)."""
        ec = self.x.config
        batch = class_out[0].shape[0]
        total = sum(c.shape[1] * c.shape[2] * c.shape[3] for c in class_out)
        cls_top, box_top, indices, classes = _post_process(
            [c.float() for c in class_out], [b.float() for b in box_out], num_levels=ec.num_levels,
            num_classes=ec.num_classes, max_detection_points=min(max_detection_points or self.config.max_detection_points, total),
        )
        dev = cls_top.device
        scale = torch.ones(batch, device=dev) if img_scale is None else torch.as_tensor(img_scale, device=dev, dtype=torch.float32)
        size = torch.tensor([[self.image_size, self.image_size]], device=dev, dtype=torch.float32) * scale[:, None]
        dets = _batch_detection(
            batch, cls_top, box_top, self.anchors.boxes.to(dev), indices, classes, scale, size,
            max_det_per_image=ec.max_det_per_image, soft_nms=ec.soft_nms,
        ).cpu().numpy()
        out = []
        for d in dets:
            keep = d[:, 4] > 0  # effdet pads to max_det_per_image with zero rows
            d = d[keep]
            out.append(Detections(d[:, :4].astype(np.float32), d[:, 4].astype(np.float32), d[:, 5].astype(np.int64) - 1))
        return out

    # ---- prediction -------------------------------------------------------------------------
    @torch.no_grad()
    def predict(
        self,
        rgb: torch.Tensor,
        x: torch.Tensor,
        mode: str = "adaptive",
        min_confidence: float = 0.5,
        img_scale: torch.Tensor | None = None,
        normalized: bool = False,
        amp: bool = False,
    ) -> list[FrameOutput]:
        """rgb (B, 3, H, W), x (B, 1, H, W) in [0, 1] -> one FrameOutput per frame.

        Modes: "rgb" / "x" (that branch alone with its own head; "x" still runs the RGB backbone,
        not its BiFPN, for scene probabilities and pooled features), "late" (both, their boxes
        fused without training), "agnostic", "adaptive", "x-adapter", "fixed:NAME". Runs in eval
        mode and restores the parts that were training.
        ``amp``: float16 autocast when the model is on CUDA (ignored on CPU); decoding is float32.
        """
        if mode not in MODES and not mode.startswith("fixed:"):
            raise ModelError(f"unknown mode {mode!r}; known: {', '.join(MODES)}, fixed:NAME")
        # Only parts in training mode are switched (and switched back): a full train()/eval()
        # walk of the module tree cost more than the RGB backbone at batch 1.
        training = [mod for mod in self._parts().values() if mod.training]
        for mod in training:
            mod.eval()
        use_amp = amp and self.device.type == "cuda"
        try:
            with torch.autocast("cuda", dtype=torch.float16, enabled=use_amp):
                r, t = self.inputs(rgb, x, normalized)
                rb = self.backbone("rgb", r)
                pooled = self.pool(rb, r)
                probs = self.classify(pooled.float())
                names: list[str | None]
                if mode == LATE:
                    outs = None
                    pair = (self.branch_outputs("rgb", self.bifpn("rgb", rb)),
                            self.branch_outputs("x", self.bifpn("x", self.backbone("x", t))))
                    names = [None] * len(pooled)
                elif mode == "rgb":
                    outs = self.branch_outputs("rgb", self.bifpn("rgb", rb))
                    names = [None] * len(pooled)
                elif mode == "x":
                    outs = self.branch_outputs("x", self.bifpn("x", self.backbone("x", t)))
                    names = [None] * len(pooled)
                else:
                    names = self.route(probs, mode, min_confidence)
                    feats = Features(self.bifpn("rgb", rb), self.x_maps(t, names), pooled)
                    outs = self.head_outputs(self.fuse(feats, names), names)
            if outs is None:
                from detector.late import late_fusion

                per = [self.decode(*o, img_scale=img_scale) for o in pair]
                dets = [late_fusion(a, b, max_det=self.x.config.max_det_per_image) for a, b in zip(*per)]
            else:
                dets = self.decode(*outs, img_scale=img_scale)
        finally:
            for mod in training:
                mod.train()
        probs_np = probs.float().cpu().numpy()
        pooled_np = pooled.float().cpu().numpy()
        return [
            FrameOutput(d.boxes, d.scores, d.classes, probs_np[i], list(self.scenes), names[i], pooled_np[i], mode)
            for i, d in enumerate(dets)
        ]

    # ---- training state ---------------------------------------------------------------------
    def _parts(self) -> dict[str, nn.Module]:
        parts: dict[str, nn.Module] = {"rgb": self.rgb, "x": self.x, "head": self.head, "classifier": self.classifier}
        parts.update({f"fusion:{n}": s for n, s in self.bank.sets.items()})
        return parts

    def _trainable_parts(self) -> set[str]:
        part = self._trainable
        if part == "none":
            return set()
        if part.startswith("fusion:"):
            return {part, "head"} if self.config.fusion.head == "trained" else {part}
        return {part}

    def set_trainable(self, part: str) -> None:
        """Choose the one part that trains: "rgb" / "x" (that whole single-modal detector),
        "fusion:NAME" (that set, plus the head when FusionConfig.head == "trained"),
        "classifier", or "none". Everything else gets requires_grad=False and stays in eval mode
        even under ``model.train()`` (frozen includes BatchNorm statistics)."""
        valid = {"none", "rgb", "x", "classifier"} | {f"fusion:{n}" for n in self.sets}
        if part not in valid:
            raise ModelError(f"unknown trainable part {part!r}; known: {', '.join(sorted(valid))}")
        self._trainable = part
        self._apply_trainable()

    def _apply_trainable(self) -> None:
        live = self._trainable_parts()
        for name, module in self._parts().items():
            module.requires_grad_(name in live)
        self.train(self.training)

    def train(self, mode: bool = True) -> "RGBXDetector":
        super().train(mode)
        if mode and hasattr(self, "_trainable"):
            live = self._trainable_parts()
            for name, module in self._parts().items():
                if name not in live:
                    module.eval()
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    # ---- bank -------------------------------------------------------------------------------
    def add_set(self, name: str, init_from: str | None = None, meta: dict | None = None, zero_rgb: bool | None = None) -> FusionSet:
        """A new fusion set (fresh init, or a copy of set ``init_from``). ``zero_rgb`` defaults to
        True only for the "x-adapter" control."""
        if init_from is not None:
            fs = self.bank.copy_of(init_from)
            if zero_rgb is not None:
                fs.zero_rgb = zero_rgb
        else:
            fs = self.bank.new_set(zero_rgb=(name == X_ADAPTER) if zero_rgb is None else zero_rgb)
        m = dict(meta or {})
        if init_from is not None:
            m.setdefault("parent", init_from)
        self.bank.add(name, fs.to(self.device), m)
        self._apply_trainable()
        return fs

    def put_set(self, name: str, fusion_set: FusionSet, meta: dict | None = None, replace: bool = False) -> None:
        """Insert an existing FusionSet (e.g. loaded from a file)."""
        self.bank.add(name, fusion_set.to(self.device), meta, replace=replace)
        self._apply_trainable()

    def remove_set(self, name: str) -> None:
        if self._trainable == f"fusion:{name}":
            self._trainable = "none"
        self.bank.remove(name)
        self._apply_trainable()

    def grow_classifier(self, scene: str) -> None:
        """Add one scene to the classifier, old rows unchanged."""
        self.classifier.grow(scene)
        self._apply_trainable()
