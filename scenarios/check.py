"""Validate every pair of a dataset (decoding both images) and summarise what it holds, so a
dataset can be trusted before a training run finds its bad file an hour in."""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any, Callable

import numpy as np

from scenarios.dataset import PairDataset
from scenarios.errors import DataError
from scenarios.labels import BOX_TOLERANCE_PX
from scenarios.readers import open_dataset
from scenarios.sample import Sample

MAX_REASONS = 100  # skip reasons listed in the summary (the count is always complete)


def validate_sample(s: Sample, n_classes: int, tol: float = BOX_TOLERANCE_PX) -> None:
    """The Sample contract, checked whatever reader produced it."""
    def bad(what: str) -> DataError:
        return DataError(f"{s.name}: {what}")

    if s.rgb.dtype != np.uint8 or s.rgb.ndim != 3 or s.rgb.shape[2] != 3:
        raise bad(f"rgb must be HxWx3 uint8, got {s.rgb.shape} {s.rgb.dtype}")
    if s.x.dtype != np.uint8 or s.x.shape != s.rgb.shape[:2]:
        raise bad(f"x must be HxW uint8 like rgb {s.rgb.shape[:2]}, got {s.x.shape} {s.x.dtype}")
    if s.boxes.shape != (len(s.labels), 4):
        raise bad(f"boxes {s.boxes.shape} do not match labels {s.labels.shape}")
    h, w = s.size
    if len(s.boxes) and ((s.boxes < -tol).any() or (s.boxes[:, [0, 2]] > w + tol).any()
                         or (s.boxes[:, [1, 3]] > h + tol).any()):
        raise bad(f"box outside the {w}x{h} image (tolerance {tol:g} px)")
    if len(s.labels) and (s.labels.min() < 0 or s.labels.max() >= n_classes):
        raise bad(f"label index outside 0..{n_classes - 1}")


def check_dataset(ds_or_path: PairDataset | Path | str, format: str = "auto",
                  skip_bad: bool = False,
                  progress: Callable[[int, int, str], None] | None = None,
                  **open_kw: Any) -> dict:
    """Decode and validate every pair; return the summary (see keys below).

    Without skip_bad the first bad pair raises DataError; with it, bad pairs are counted in
    ``skipped`` with their reasons. Reads only: nothing is written anywhere."""
    if isinstance(ds_or_path, PairDataset):
        ds = ds_or_path
    else:
        ds = open_dataset(ds_or_path, format=format, skip_bad=skip_bad, **open_kw)
    names = list(ds.class_names)
    skipped = list(getattr(ds, "skipped", []))  # found while indexing
    classes: Counter = Counter({n: 0 for n in names})
    scenes: Counter = Counter()
    splits: Counter = Counter()
    sizes: Counter = Counter()
    pairs = labelled = boxes = 0
    total = len(ds)
    for i in range(total):
        info = ds.infos[i]
        try:
            s = ds.load(i)
            validate_sample(s, len(names))
        except DataError as e:
            if not skip_bad:
                raise
            skipped.append((info.name, str(e)))
        else:
            pairs += 1
            labelled += s.labelled
            boxes += len(s.boxes)
            classes.update(names[k] for k in s.labels)
            scenes[s.scene if s.scene is not None else "none"] += 1
            if info.split is not None:
                splits[info.split] += 1
            sizes[f"{s.size[1]}x{s.size[0]}"] += 1
        if progress is not None:
            progress(i + 1, total, info.name)
    summary = {
        "path": str(getattr(ds, "root", ds_or_path)),
        "format": getattr(ds, "format_name", None),
        "pairs": pairs,
        "labelled": labelled,
        "unlabelled": pairs - labelled,
        "boxes": boxes,
        "classes": dict(classes),
        "scenes": dict(scenes),
        "sizes": dict(sizes),
        "skipped": {
            "count": len(skipped),
            "reasons": [{"name": n, "reason": r} for n, r in skipped[:MAX_REASONS]],
        },
        "box_tolerance_px": BOX_TOLERANCE_PX,
    }
    if splits:
        summary["splits"] = dict(splits)
    unmatched = getattr(ds, "unmatched_scene_rows", [])
    if unmatched:  # rows that named no pair would otherwise vanish without a word
        summary["scenes_csv_unmatched"] = {"count": len(unmatched), "names": unmatched[:MAX_REASONS]}
    return summary
