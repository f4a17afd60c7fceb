"""PNG encode time and size per row filter, as the store encodes frames (level 1, RLE strategy):
rendered world frames at 128 and 256 px, and the images of any folders given (camera frames).
Each filter's bytes decode to the same pixels (checked). Prints one JSON line per image set:

    OMP_NUM_THREADS=1 python docs/results/onnx/png_filters.py [FOLDER ...] > LOG

Timings are medians of 5 rounds; within a round the filters take turns image by image.
"""
from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from memory.blobs import PNG_FILTERS, decode_png, encode_png
from scenarios.world import render_sample

CLASSES = ["person", "car", "bicycle"]


def world(size: int, n: int = 12) -> list[np.ndarray]:
    scenes = ["day", "night", "fog", "snow", "overcast"]
    return [render_sample(scenes[k % len(scenes)], k, size=size, classes=CLASSES).rgb for k in range(n)]


def _load(path: Path) -> np.ndarray:
    """RGB, or one channel when the file is gray (stored as the store stores an X image)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img.ndim == 3 and (img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all():
        return np.ascontiguousarray(img[..., 0])
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def folder(path: Path, n: int = 6) -> list[np.ndarray]:
    files = sorted(p for p in path.rglob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))[:n]
    return [_load(p) for p in files]


def measure(label: str, images: list[np.ndarray], rounds: int = 5) -> dict:
    names = ["all", "up", "sub", "none", "fast"]
    for name in names:  # warm-up, and the lossless check
        for img in images:
            assert np.array_equal(decode_png(encode_png(img, row_filter=name)), img)
    per: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(rounds):
        total = dict.fromkeys(names, 0.0)
        for img in images:
            for name in names:
                t = time.perf_counter()
                encode_png(img, row_filter=name)
                total[name] += time.perf_counter() - t
        for name in names:
            per[name].append(total[name] / len(images))
    ms = {name: statistics.median(v) * 1000 for name, v in per.items()}
    kb = {name: sum(len(encode_png(img, row_filter=name)) for img in images) / len(images) / 1000 for name in names}
    return {"images": label, "n": len(images), "shape": list(images[0].shape),
            "ms": {k: round(v, 3) for k, v in ms.items()}, "kB": {k: round(v, 1) for k, v in kb.items()},
            "time_vs_all": {k: round(ms[k] / ms["all"], 3) for k in names},
            "bytes_vs_all": {k: round(kb[k] / kb["all"], 3) for k in names}}


def main() -> None:
    assert set(PNG_FILTERS) >= {"all", "up", "sub", "none", "fast"}
    sets = [(f"world {s} px", world(s)) for s in (128, 256)]
    sets += [("/".join(Path(a).parts[-2:]), folder(Path(a))) for a in sys.argv[1:]]
    for label, images in sets:
        if images:
            print(json.dumps(measure(label, images)), flush=True)


if __name__ == "__main__":
    main()
