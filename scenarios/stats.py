"""Object-vs-background contrast per scene and modality: the measurable reason fusion must be
scene-specific (each modality has to win somewhere).

Definition (per box, per image channel, 8-bit values):

    C = |mean(core) - mean(ring)| / (std(ring) + 4)

``core`` is the central half of the box (half its width and height), where the object is,
whatever its outline; ``ring`` is a band around the box (a quarter of the box size, at least 2
pixels wide, clipped to the image) that is not inside any box. The difference of means is what
separates the object from its surround; dividing by the ring's spread (texture, clutter, sensor
noise) makes the number a signal-to-clutter ratio, so a dark, noisy night RGB frame scores low
even though its mean differences are not zero, and automatic gain (which scales everything) does
not change it; the +4 keeps flat surrounds from exploding. For RGB the score is the maximum over
the three channels (colour alone can separate an object). Only boxes are used, so the same number
is computed on real datasets (any ``PairDataset``).
"""
from __future__ import annotations

import json
from typing import Iterable, Sequence

import numpy as np

from scenarios.sample import DEFAULT_CLASSES, Sample

RING_FRACTION = 0.25
NOISE_FLOOR = 4.0


def box_contrasts(img: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Contrast C (see module docstring) of each box in ``img`` (HxW or HxWxC uint8)."""
    img = img.astype(np.float32)
    if img.ndim == 2:
        img = img[:, :, None]
    h, w = img.shape[:2]
    inside = np.zeros((h, w), bool)
    ib = np.round(boxes).astype(int)
    for x0, y0, x1, y1 in ib:
        inside[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = True
    out = np.zeros(len(boxes), np.float32)
    for k, (x0, y0, x1, y1) in enumerate(boxes):
        bw, bh = x1 - x0, y1 - y0
        cx0, cx1 = int(round(x0 + bw / 4)), int(round(x1 - bw / 4))
        cy0, cy1 = int(round(y0 + bh / 4)), int(round(y1 - bh / 4))
        cx1, cy1 = max(cx1, cx0 + 1), max(cy1, cy0 + 1)
        core = img[max(cy0, 0):min(cy1, h), max(cx0, 0):min(cx1, w)].reshape(-1, img.shape[2])
        m = max(2, int(round(RING_FRACTION * max(bw, bh))))
        rx0, ry0 = max(int(x0) - m, 0), max(int(y0) - m, 0)
        rx1, ry1 = min(int(np.ceil(x1)) + m, w), min(int(np.ceil(y1)) + m, h)
        ring_sel = ~inside[ry0:ry1, rx0:rx1]
        ring = img[ry0:ry1, rx0:rx1][ring_sel]
        if len(core) == 0 or len(ring) < 4:
            out[k] = np.nan
            continue
        c = np.abs(core.mean(0) - ring.mean(0)) / (ring.std(0) + NOISE_FLOOR)
        out[k] = float(c.max())
    return out


def sample_contrasts(s: Sample) -> tuple[np.ndarray, np.ndarray]:
    """(RGB contrasts, X contrasts) of every box of a sample."""
    return box_contrasts(s.rgb, s.boxes), box_contrasts(s.x, s.boxes)


def contrast_of(samples: Iterable[Sample]) -> dict[str, dict]:
    """Per-scene mean contrast of RGB and X over all boxes of ``samples`` (any dataset)."""
    acc: dict[str, list[list[np.ndarray]]] = {}
    for s in samples:
        r, x = sample_contrasts(s)
        a = acc.setdefault(s.scene or "?", [[], []])
        a[0].append(r)
        a[1].append(x)
    table = {}
    for scene, (r, x) in acc.items():
        r, x = np.concatenate(r), np.concatenate(x)
        ok = ~(np.isnan(r) | np.isnan(x))
        rm, xm = (float(r[ok].mean()), float(x[ok].mean())) if ok.any() else (float("nan"),) * 2
        table[scene] = {"rgb": round(rm, 4), "x": round(xm, 4), "boxes": int(ok.sum()),
                        "winner": "rgb" if rm > xm else "x",
                        "ratio_x_over_rgb": round(xm / rm, 3) if rm > 0 else None}
    return table


def contrast_table(scenes: Sequence[str] | None = None, per_scene: int = 24, size: int = 128,
                   modality: str = "thermal", seed: int = 0, density: float | None = None,
                   classes: Sequence[str] = DEFAULT_CLASSES) -> dict[str, dict]:
    """Render ``per_scene`` stills of each scene and tabulate RGB vs X contrast per scene."""
    from scenarios.scenes import scene_names
    from scenarios.world import check_scenes, render_sample

    scenes = check_scenes(scenes or scene_names())
    table = {}
    for sc in scenes:
        samples = (render_sample(sc, 1_000_000 + seed * 10_000 + i, size, modality, density,
                                 classes) for i in range(per_scene))
        table.update(contrast_of(samples))
    return table


def format_table(table: dict[str, dict], modality: str = "x") -> str:
    """The table as aligned text (one row per scene)."""
    lines = [f"{'scene':<10} {'rgb':>7} {modality:>8} {'boxes':>6}  winner"]
    for sc, r in table.items():
        win = "rgb" if r["winner"] == "rgb" else modality
        lines.append(f"{sc:<10} {r['rgb']:>7.3f} {r['x']:>8.3f} {r['boxes']:>6}  {win}")
    return "\n".join(lines)


def table_json(table: dict[str, dict]) -> str:
    return json.dumps(table)
