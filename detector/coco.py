"""COCO scoring through pycocotools (never a hand-written AP), with per-subset and bootstrap
statistics that reuse ONE ``COCOeval.evaluate()``: per-image matching is done once, then
``accumulate()`` runs on any multiset of images (a scene, a bootstrap resample)."""
from __future__ import annotations

import contextlib
import copy
import io
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval


@dataclass
class ImageDetections:
    """Detections of one image in ORIGINAL pixels: xyxy boxes, scores, 0-based classes (the
    fields of ``detector.model.Detections``, which is accepted wherever this is)."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray

    @staticmethod
    def empty() -> "ImageDetections":
        return ImageDetections(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64))


def ground_truth_dict(image_ids: Sequence[int], sizes: Sequence[tuple[int, int]],
                      boxes: Sequence[np.ndarray], labels: Sequence[np.ndarray],
                      class_names: Sequence[str]) -> dict:
    """A COCO ground-truth dict (category id = label + 1, as the paired format writes it)."""
    images, anns = [], []
    for iid, (w, h), bx, lb in zip(image_ids, sizes, boxes, labels):
        images.append({"id": int(iid), "width": int(w), "height": int(h)})
        for b, c in zip(np.asarray(bx, np.float64).reshape(-1, 4), np.asarray(lb).reshape(-1)):
            bw, bh = float(b[2] - b[0]), float(b[3] - b[1])
            anns.append({"id": len(anns) + 1, "image_id": int(iid), "category_id": int(c) + 1,
                         "bbox": [float(b[0]), float(b[1]), bw, bh], "area": bw * bh, "iscrowd": 0})
    cats = [{"id": k + 1, "name": n} for k, n in enumerate(class_names)]
    return {"images": images, "annotations": anns, "categories": cats}


def results_list(image_ids: Sequence[int], dets: Sequence[ImageDetections]) -> list[dict]:
    """Detections in the COCO results format ([x, y, w, h], category id = label + 1)."""
    out = []
    for iid, d in zip(image_ids, dets):
        for b, s, c in zip(np.asarray(d.boxes, np.float64).reshape(-1, 4), d.scores, d.classes):
            out.append({"image_id": int(iid), "category_id": int(c) + 1,
                        "bbox": [round(float(b[0]), 3), round(float(b[1]), 3),
                                 round(float(b[2] - b[0]), 3), round(float(b[3] - b[1]), 3)],
                        "score": round(float(s), 5)})
    return out


def _quiet():
    return contextlib.redirect_stdout(io.StringIO())


class CocoScorer:
    """pycocotools bbox evaluation of one detection run; ``stats``/``bootstrap`` on subsets.

    Positions refer to ``image_ids`` as given (one entry per image, ids unique). ``map50_only``:
    match at IoU 0.5, area "all" and 100 detections only, the one cell mAP@0.5 reads, so its
    value is the full evaluation's; map75 and map are then None. For the scores read every epoch
    (early stopping, the gate), where the full matching over 10 thresholds and 4 areas was a
    quarter of an adaptation job."""

    def __init__(self, gt: dict, results: list[dict], map50_only: bool = False):
        self.map50_only = map50_only
        with _quiet():
            self.gt = COCO()
            self.gt.dataset = copy.deepcopy(gt)
            self.gt.createIndex()
            self.dt = self.gt.loadRes(results) if results else None
            self.class_names = [c["name"] for c in sorted(gt["categories"], key=lambda c: c["id"])]
            self.ev = COCOeval(self.gt, self.dt if self.dt is not None else COCO(), "bbox")
            if self.dt is None:
                self.ev.cocoDt.dataset = {"images": gt["images"], "annotations": [], "categories": gt["categories"]}
                self.ev.cocoDt.createIndex()
            self.ev.params.imgIds = sorted(img["id"] for img in gt["images"])
            if map50_only:
                pr = self.ev.params
                a_all = list(pr.areaRngLbl).index("all")
                pr.iouThrs = np.array([0.5])
                pr.areaRng, pr.areaRngLbl, pr.maxDets = [pr.areaRng[a_all]], ["all"], [max(pr.maxDets)]
            self.ev.evaluate()
        self.sorted_ids = list(self.ev._paramsEval.imgIds)
        self._pos_of = {iid: k for k, iid in enumerate(self.sorted_ids)}
        self.order = [img["id"] for img in gt["images"]]

    def _precision(self, positions: Sequence[int]) -> np.ndarray:
        """COCOeval.accumulate() on the images at ``positions`` (repetition allowed), for area
        "all" and the largest maxDets only (the values reported; 4x less work per resample).
        Returns precision [T, R, K]."""
        ev, pe = self.ev, self.ev._paramsEval
        k_n, a_n, i_n = len(pe.catIds), len(pe.areaRng), len(pe.imgIds)
        a_all = list(pe.areaRngLbl).index("all")
        cols = [self._pos_of[self.order[p]] for p in positions]
        sub = copy.copy(ev)
        sub.evalImgs = [ev.evalImgs[k * a_n * i_n + a_all * i_n + i] for k in range(k_n) for i in cols]
        sub_pe = copy.copy(pe)
        sub_pe.imgIds = list(range(len(cols)))
        sub_pe.areaRng, sub_pe.areaRngLbl = [pe.areaRng[a_all]], ["all"]
        sub_pe.maxDets = [max(pe.maxDets)]
        sub._paramsEval = sub_pe
        with _quiet():
            sub.accumulate(sub_pe)
        return sub.eval["precision"][:, :, :, 0, 0]

    def stats(self, positions: Sequence[int] | None = None) -> dict:
        """mAP@0.5, mAP@0.75, mAP@[.5:.95] and per-class AP@0.5 (area all, 100 dets), as
        COCOeval.summarize computes them; None where no ground truth defines the value."""
        positions = range(len(self.order)) if positions is None else positions
        prec = self._precision(list(positions))
        thr = self.ev.params.iouThrs
        t50 = int(np.argmin(np.abs(thr - 0.5)))
        t75 = int(np.argmin(np.abs(thr - 0.75)))

        def mean(a):
            a = a[a > -1]
            return float(a.mean()) if a.size else None

        full = not self.map50_only  # with one threshold matched, only mAP@0.5 is defined
        return {"map50": mean(prec[t50]), "map75": mean(prec[t75]) if full else None, "map": mean(prec) if full else None,
                "ap50_per_class": {n: mean(prec[t50, :, k]) for k, n in enumerate(self.class_names)}}

    def bootstrap_values(self, positions: Sequence[int] | None = None, n: int = 200, seed: int = 0,
                         key: str = "map50") -> list[float | None]:
        """``key`` on each of ``n`` resamples of the images with replacement. The resamples
        depend only on (positions, n, seed), so two scorers on the same images get the same
        draws: their per-draw differences give a paired interval."""
        positions = np.asarray(range(len(self.order)) if positions is None else positions)
        if n <= 0 or positions.size == 0:
            return []
        rng = np.random.default_rng(seed)
        return [self.stats(rng.choice(positions, positions.size, replace=True))[key] for _ in range(n)]

    def bootstrap(self, positions: Sequence[int] | None = None, n: int = 200, seed: int = 0,
                  level: float = 0.95, key: str = "map50") -> tuple[float, float] | None:
        """Percentile interval of ``key`` over images resampled with replacement (seeded)."""
        return percentile_interval(self.bootstrap_values(positions, n, seed, key), level)


def percentile_interval(values: Sequence[float | None], level: float = 0.95) -> tuple[float, float] | None:
    values = [v for v in values if v is not None]
    if not values:
        return None
    lo, hi = np.quantile(values, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def paired_interval(a: Sequence[float | None], b: Sequence[float | None],
                    level: float = 0.95) -> tuple[float, float] | None:
    """Interval of a - b over the same bootstrap draws (see ``bootstrap_values``): far tighter
    than comparing two separate intervals, because both methods see the same hard images."""
    return percentile_interval([x - y for x, y in zip(a, b) if x is not None and y is not None], level)


def map_of(gt: dict, results: list[dict]) -> dict:
    """Whole-set COCO stats of one run (convenience for tests and quick checks)."""
    return CocoScorer(gt, results).stats()


def score_prepared(ps, dets: Sequence[ImageDetections], map50_only: bool = False) -> "CocoScorer":
    """A scorer for detections on a ``detector.data.PreparedSet`` (ground truth in original pixels)."""
    gts = [ps.gt_original(i) for i in range(len(ps))]
    gt = ground_truth_dict(ps.image_ids, ps.orig_size, [g[0] for g in gts], [g[1] for g in gts], ps.class_names)
    return CocoScorer(gt, results_list(ps.image_ids, dets), map50_only=map50_only)
