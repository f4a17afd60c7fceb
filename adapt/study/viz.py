"""Pictures of what the detector does: detections on both modalities per mode, and the per-scene
channel-attention plot of the paper's figure (normalised CBAM channel weights, RGB channels in
crimson, X channels in black).

Attention normalisation (``attention_profile``): the set's channel weights (sigmoid outputs in
(0, 1), one (2C,) vector per BiFPN level and frame) are averaged over frames and over levels,
then DIVIDED BY THEIR MAXIMUM, so the largest channel reads 1. Division (not min-max) keeps the
ratios between channels, so ``attention_share`` (X weight / (X + RGB)) is the same before and
after normalisation and profiles of different sets can be compared by their share.

Images are drawn in RGB order (as ``scenarios.sample.Sample`` holds them) and written as PNG
with OpenCV; plots use matplotlib's Agg backend (no display needed). Files appear atomically
(temporary name, then rename).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import cv2
import numpy as np
import torch

from detector.checkpoint import atomic_write as write_atomic
from detector.data import PreparedSet, make_batch, prepare, to_unit
from detector.errors import ModelError
from detector.evaluate import available_modes
from detector.model import MODES, RGBXDetector

Progress = Callable[[int, int, str], None]

RGB_COLOUR = "crimson"  # the paper's figure: RGB channels crimson, thermal (X) channels black
X_COLOUR = "black"
GT_COLOUR = (255, 255, 255)  # ground truth: thin white boxes
DEFAULT_THRESHOLD = 0.3
NORMALISATION = "channel weights averaged over frames and BiFPN levels, divided by their maximum"


# ------------------------------------------------------------------------------- attention
def _prepared(model: RGBXDetector, data, indices: Sequence[int] | None) -> PreparedSet:
    """A PreparedSet (its items ``indices``, all when None) or a dataset letterboxed now."""
    if isinstance(data, PreparedSet):
        if data.size != model.image_size:
            raise ModelError(f"prepared set is {data.size} px, the model wants {model.image_size} px")
        return data if indices is None else data.subset(indices)
    return prepare(data, indices, model.image_size)


@torch.no_grad()
def attention_weights(model: RGBXDetector, prepared_or_dataset, indices: Sequence[int] | None,
                      set_name: str, batch_size: int = 16) -> np.ndarray:
    """Raw channel weights of ``set_name`` averaged over the frames: (num_levels, 2C) in (0, 1)."""
    model.bank[set_name]  # unknown set -> ModelError before any work
    ps = _prepared(model, prepared_or_dataset, indices)
    if len(ps) == 0:
        raise ModelError("no frames to compute attention on")
    total, n = None, 0
    for start in range(0, len(ps), batch_size):
        b = make_batch(ps, range(start, min(len(ps), start + batch_size)))
        feats = model.frozen_features(b.rgb.to(model.device), b.x.to(model.device))
        att = model.channel_attention(feats, set_name)  # (L, B, 2C)
        s = att.astype(np.float64).sum(axis=1)
        total = s if total is None else total + s
        n += att.shape[1]
    return total / n


def normalize_profile(weights: np.ndarray) -> np.ndarray:
    """(.., 2C) weights -> level mean (2C,) divided by its maximum (largest channel = 1)."""
    w = np.asarray(weights, np.float64)
    w = w.reshape(-1, w.shape[-1]).mean(axis=0)
    return w / max(float(w.max()), 1e-12)


def attention_profile(model: RGBXDetector, prepared_or_dataset, indices: Sequence[int] | None,
                      set_name: str, batch_size: int = 16) -> np.ndarray:
    """The paper's attention plot data: channel weights of set ``set_name`` on these frames,
    averaged over frames and BiFPN levels, divided by the maximum -> (2C,) in (0, 1]; [:C] RGB
    channels, [C:] X channels. ``prepared_or_dataset``: a PreparedSet or any PairDataset;
    ``indices`` into it (None = all)."""
    return normalize_profile(attention_weights(model, prepared_or_dataset, indices, set_name, batch_size))


def attention_share(profile: np.ndarray) -> float:
    """Mean X weight / (mean X + mean RGB) of a (2C,) profile (or (L, 2C) weights): 0.5 means
    equal attention, above 0.5 more on X. Invariant to scaling, so normalised or not."""
    w = np.asarray(profile, np.float64)
    w = w.reshape(-1, w.shape[-1]).mean(axis=0)
    c = len(w) // 2
    rgb, x = float(w[:c].mean()), float(w[c:].mean())
    return x / max(x + rgb, 1e-12)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_attention(profiles: Mapping[str, np.ndarray | None], path: str | Path, title: str | None = None,
                   ncols: int = 1) -> Path:
    """One panel per profile (name -> (2C,) normalised weights): a bar per channel, RGB channels
    in crimson then X channels in black, the mean RGB / mean X weight and the X share in each
    panel's title, one legend for the figure. Panels fill ``ncols`` columns row by row; a None
    profile leaves its cell empty with its name written in it (e.g. a scene without its own set),
    so columns can line up by kind. Returns ``path`` (PNG)."""
    if not any(p is not None for p in profiles.values()):
        raise ModelError("no attention profiles to plot")
    plt = _plt()
    n = len(profiles)
    ncols = max(1, min(ncols, n))
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(6.5 * ncols, 1.7 * nrows + 0.9), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    handles = None
    for ax, (name, p) in zip(axes.flat, profiles.items()):
        if p is None:
            ax.axis("off")
            ax.text(0.5, 0.5, name, ha="center", va="center", fontsize=8, color="0.4", transform=ax.transAxes)
            continue
        w = np.asarray(p, np.float64).reshape(-1)
        c = len(w) // 2
        rgb_bars = ax.bar(np.arange(c), w[:c], width=1.0, color=RGB_COLOUR)
        x_bars = ax.bar(np.arange(c, 2 * c), w[c:], width=1.0, color=X_COLOUR)
        handles = handles or (rgb_bars, x_bars)
        ax.set_xlim(-0.5, 2 * c - 0.5)
        ax.set_ylim(0, max(1.05, float(w.max()) * 1.05))
        ax.set_title(f"{name}: mean RGB {w[:c].mean():.3f}, mean X {w[c:].mean():.3f} "
                     f"(X share {attention_share(w):.3f})", fontsize=8)
        ax.set_ylabel("norm. weight", fontsize=7)
        ax.set_xlabel(f"channel ({c} RGB | {c} X, mean over BiFPN levels)", fontsize=7)
        ax.tick_params(labelsize=7)
    fig.suptitle(title or "normalised channel attention (divided by the maximum)", fontsize=9, x=0.4)
    fig.legend(handles, ["RGB channels", "X channels"], loc="upper right", fontsize=7, ncols=2)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))
    write_atomic(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)
    return Path(path)


# ------------------------------------------------------------------------------ detections
def class_colours(n: int) -> list[tuple[int, int, int]]:
    """n distinct RGB colours (matplotlib's tab10, then tab20) for class ids 0..n-1."""
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [tuple(int(round(v * 255)) for v in cmap(i % cmap.N)[:3]) for i in range(n)]


@dataclass
class Pair:
    """What draw_detections draws on: rgb (H, W, 3) uint8 RGB, x (H, W) uint8, optional ground
    truth (xyxy pixels, 0-based labels)."""

    rgb: np.ndarray
    x: np.ndarray
    gt_boxes: np.ndarray | None = None
    gt_labels: np.ndarray | None = None


def as_pair(sample_or_arrays) -> Pair:
    """A Sample, a Pair, or a tuple (rgb, x[, gt_boxes, gt_labels])."""
    if isinstance(sample_or_arrays, Pair):
        return sample_or_arrays
    if hasattr(sample_or_arrays, "rgb") and hasattr(sample_or_arrays, "x"):
        s = sample_or_arrays
        return Pair(s.rgb, s.x, getattr(s, "boxes", None), getattr(s, "labels", None))
    parts = tuple(sample_or_arrays)
    if len(parts) not in (2, 4):
        raise ModelError("draw_detections wants a Sample or (rgb, x[, gt_boxes, gt_labels])")
    return Pair(*parts)


def _text(img: np.ndarray, lines: Sequence[str], scale: float) -> None:
    """Caption lines on a dark banner across the top of ``img`` (in place)."""
    if not lines:
        return
    font, th = cv2.FONT_HERSHEY_SIMPLEX, 1
    (_, h), base = cv2.getTextSize("Ag", font, scale, th)
    step = h + base + 3
    img[: step * len(lines) + 2] = (img[: step * len(lines) + 2] * 0.35).astype(np.uint8)
    for k, line in enumerate(lines):
        cv2.putText(img, line, (3, (k + 1) * step - base), font, scale, (255, 255, 255), th, cv2.LINE_AA)


def _boxes(img: np.ndarray, boxes, labels, colours, thickness: int, scores=None, names=None,
           colour=None, font_scale: float = 0.35) -> None:
    for k, (b, lab) in enumerate(zip(np.asarray(boxes, np.float64).reshape(-1, 4), labels)):
        col = colour or colours[int(lab) % len(colours)]
        x0, y0, x1, y1 = (int(round(v)) for v in b)
        cv2.rectangle(img, (x0, y0), (x1, y1), col, thickness, cv2.LINE_8)  # crisp edges
        if scores is not None:
            name = names[int(lab)] if names is not None and 0 <= int(lab) < len(names) else str(int(lab))
            cv2.putText(img, f"{name} {float(scores[k]):.2f}", (x0 + 1, max(y0 - 3, 8)),
                        cv2.FONT_HERSHEY_SIMPLEX, font_scale, col, 1, cv2.LINE_AA)


def draw_detections(sample_or_arrays, detections, class_names: Sequence[str],
                    score_threshold: float = DEFAULT_THRESHOLD, caption: Sequence[str] | str = (),
                    side: int | None = 256, show_gt: bool = True) -> np.ndarray:
    """RGB and X side by side with the same boxes on both: predictions (``detections``: anything
    with boxes xyxy in the pair's pixels, scores and classes, e.g. Detections / FrameOutput, or
    None) with score >= ``score_threshold`` thick in class colours with name and score, ground
    truth thin white. Both images are resized so their shorter side is ``side`` pixels (None: as
    they are), so text stays legible on tiny frames and a grid of large frames stays small.
    Returns (H', 2 W', 3) uint8 RGB."""
    pair = as_pair(sample_or_arrays)
    rgb, x = np.asarray(pair.rgb, np.uint8), np.asarray(pair.x, np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or x.shape[:2] != rgb.shape[:2]:
        raise ModelError(f"draw_detections: rgb {rgb.shape} and x {x.shape} do not pair")
    h, w = rgb.shape[:2]
    f = 1.0 if side is None else side / min(h, w)
    size = (int(round(w * f)), int(round(h * f)))
    interp = cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR
    panels = [cv2.resize(rgb, size, interpolation=interp),
              cv2.cvtColor(cv2.resize(x, size, interpolation=interp), cv2.COLOR_GRAY2RGB)]
    colours = class_colours(max(len(class_names), 1))
    font = 0.35 if size[0] < 400 else 0.5
    for img in panels:
        if show_gt and pair.gt_boxes is not None and len(pair.gt_boxes):
            labels = pair.gt_labels if pair.gt_labels is not None else np.zeros(len(pair.gt_boxes), np.int64)
            _boxes(img, np.asarray(pair.gt_boxes) * f, labels, colours, 1, colour=GT_COLOUR)
        if detections is not None and len(detections.scores):
            keep = np.asarray(detections.scores) >= score_threshold
            _boxes(img, np.asarray(detections.boxes)[keep] * f, np.asarray(detections.classes)[keep], colours, 2,
                   scores=np.asarray(detections.scores)[keep], names=list(class_names), font_scale=font)
    tile = np.concatenate([panels[0], np.full((size[1], 2, 3), 255, np.uint8), panels[1]], axis=1)
    _text(tile, [caption] if isinstance(caption, str) else list(caption), font + 0.05)
    return tile


def check_modes(model: RGBXDetector, modes: Sequence[str]) -> list[str]:
    """Modes as given, each known and runnable by this model's bank (ModelError otherwise)."""
    modes = list(modes)
    if not modes:
        raise ModelError("no modes to draw")
    for m in modes:
        if m not in MODES and not m.startswith("fixed:"):
            raise ModelError(f"unknown mode {m!r}; known: {', '.join(MODES)}, fixed:NAME")
        if not available_modes(model, [m]):
            raise ModelError(f"mode {m!r} needs a fusion set the bank lacks (sets: {', '.join(model.sets) or 'none'})")
    return modes


def _caption(mode: str, out) -> str:
    if out.set_name is None:
        return f"{mode} (own head)"
    text = f"{mode}: set {out.set_name}"
    if mode == "adaptive" and out.scenes:
        text += f" ({out.scene} p={float(out.scene_probs.max()):.2f})"
    return text


def _legend(class_names: Sequence[str], width: int, threshold: float) -> np.ndarray:
    bar = np.full((22, width, 3), 255, np.uint8)
    xpos = 4
    for name, col in zip(class_names, class_colours(len(class_names))):
        cv2.rectangle(bar, (xpos, 6), (xpos + 14, 16), col, -1)
        cv2.putText(bar, name, (xpos + 18, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        xpos += 30 + 9 * len(name)
    cv2.putText(bar, f"predictions: score >= {threshold:g}, thick, class colour; ground truth: thin white",
                (xpos + 10, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return bar


@torch.no_grad()
def detection_grid(model: RGBXDetector, dataset, indices: Sequence[int], modes: Sequence[str],
                   path: str | Path, score_threshold: float = DEFAULT_THRESHOLD, min_confidence: float = 0.5,
                   tile_side: int = 192, progress: Progress | None = None) -> Path:
    """One PNG: a row per frame (``dataset[indices]``), a column per mode, each cell RGB | X with
    that mode's predictions (model.predict on the letterboxed pair, boxes back in original
    pixels through img_scale) and the ground truth; mode and chosen set on each cell, frame name
    and scene left of each row. Returns ``path``."""
    modes = check_modes(model, modes)
    indices = list(indices)
    if not indices:
        raise ModelError("no frames to draw")
    ps = prepare(dataset, indices, model.image_size)
    rgb, x = to_unit(ps.rgb).to(model.device), to_unit(ps.x).to(model.device)
    img_scale = torch.as_tensor(1.0 / ps.scale, dtype=torch.float32)
    outs = {}
    for k, m in enumerate(modes):
        outs[m] = model.predict(rgb, x, mode=m, min_confidence=min_confidence, img_scale=img_scale)
        if progress is not None:
            progress(k + 1, len(modes), m)
    rows = []
    for r, i in enumerate(indices):
        s = dataset.load(i)
        cells = [draw_detections(s, outs[m][r], model.class_names, score_threshold,
                                 caption=[_caption(m, outs[m][r])], side=tile_side)
                 for m in modes]
        h = cells[0].shape[0]
        gap = np.full((h, 6, 3), 255, np.uint8)
        row = np.concatenate([c for cell in cells for c in (cell, gap)][:-1], axis=1)
        head = np.full((16, row.shape[1], 3), 255, np.uint8)
        cv2.putText(head, f"{s.name}  scene {s.scene}  ({len(s.labels)} objects)", (3, 12),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([head, row], axis=0))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    grid = np.concatenate([_legend(model.class_names, width, score_threshold)] + rows, axis=0)
    return write_png(path, grid)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """An RGB uint8 image as PNG, atomically."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ModelError(f"{path}: PNG encoding failed")
    return write_atomic(path, lambda p: p.write_bytes(buf.tobytes()))
