"""Contact sheet: a few RGB | X pairs per scene with their boxes, one row per scene, so a person
can see at a glance what a rendered (or real) dataset looks like."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from scenarios.files import atomic_write
from scenarios.sample import Sample

# BGR colours per class index (cycled)
PALETTE = [(60, 60, 255), (60, 220, 60), (255, 140, 40), (0, 220, 255), (255, 60, 255),
           (255, 255, 60)]


class SheetCollector:
    """Keeps up to ``per_scene`` samples per scene, every ``stride``-th one seen (a callable to
    pass as ``keep=`` to the renderers, so the sheet needs no second render)."""

    def __init__(self, per_scene: int = 3, stride: int = 1):
        self.per_scene, self.stride = per_scene, max(1, stride)
        self.samples: dict[str, list[Sample]] = {}
        self._seen: dict[str, int] = {}

    def __call__(self, s: Sample) -> None:
        key = s.scene or "?"
        n = self._seen.get(key, 0)
        self._seen[key] = n + 1
        kept = self.samples.setdefault(key, [])
        if n % self.stride == 0 and len(kept) < self.per_scene:
            kept.append(s)


def _cell(s: Sample, height: int) -> np.ndarray:
    rgb = cv2.cvtColor(s.rgb, cv2.COLOR_RGB2BGR)
    x = cv2.cvtColor(s.x, cv2.COLOR_GRAY2BGR)
    scale = height / s.rgb.shape[0]
    w = max(1, int(round(s.rgb.shape[1] * scale)))
    rgb = cv2.resize(rgb, (w, height), interpolation=cv2.INTER_AREA)
    x = cv2.resize(x, (w, height), interpolation=cv2.INTER_AREA)
    for img in (rgb, x):
        for box, label in zip(s.boxes, s.labels):
            x0, y0, x1, y1 = (int(round(v * scale)) for v in box)
            cv2.rectangle(img, (x0, y0), (max(x0, x1 - 1), max(y0, y1 - 1)),
                          PALETTE[int(label) % len(PALETTE)], 1)
    return np.hstack([rgb, np.full((height, 2, 3), 255, np.uint8), x])


def contact_sheet(samples: Iterable[Sample] | dict[str, list[Sample]], path: str | Path,
                  class_names: Sequence[str] = (), per_scene: int = 3,
                  height: int = 128) -> Path:
    """Write a PNG with one row per scene of up to ``per_scene`` RGB|X pairs (boxes drawn),
    a legend of class colours, and return its path. Written to a temp name, then renamed."""
    if not isinstance(samples, dict):
        col = SheetCollector(per_scene)
        for s in samples:
            col(s)
        samples = col.samples
    label_w = 90
    rows = []
    for scene, items in samples.items():
        cells = [_cell(s, height) for s in items[:per_scene]]
        if not cells:
            continue
        gap = np.zeros((height, 6, 3), np.uint8)
        row = np.hstack([c for cell in cells for c in (cell, gap)])
        label = np.zeros((height, label_w, 3), np.uint8)
        cv2.putText(label, scene[:10], (4, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.hstack([label, row]))
    width = max((r.shape[1] for r in rows), default=label_w)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0))) for r in rows]
    legend = np.zeros((22, width, 3), np.uint8)
    xpos = 4
    for k, name in enumerate(class_names):
        cv2.putText(legend, name, (xpos, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    PALETTE[k % len(PALETTE)], 1, cv2.LINE_AA)
        xpos += 10 + 9 * len(name)
    sheet = np.vstack([legend] + rows)
    path = Path(path)

    ok, png = cv2.imencode(".png", sheet)
    if not ok:
        raise OSError(f"{path}: could not encode contact sheet")
    return atomic_write(path, lambda tmp: tmp.write_bytes(png.tobytes()))
