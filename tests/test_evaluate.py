"""Our COCO scoring is pycocotools: equal to a plain COCOeval run, per subset too, and sane on
perfect, empty and class-without-ground-truth cases."""
from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from detector.coco import CocoScorer, ImageDetections, ground_truth_dict, map_of, paired_interval, results_list
from detector.evaluate import write_detections

CLASSES = ["person", "car", "bicycle"]


def _case(seed=0, n_images=6):
    rng = np.random.default_rng(seed)
    ids = [int(i) for i in rng.choice(1000, n_images, replace=False)]
    boxes, labels = [], []
    for _ in ids:
        n = int(rng.integers(1, 6))
        xy = rng.uniform(0, 60, (n, 2))
        wh = rng.uniform(6, 35, (n, 2))
        boxes.append(np.c_[xy, xy + wh].astype(np.float32))
        labels.append(rng.integers(0, 3, n))
    gt = ground_truth_dict(ids, [(120, 100)] * n_images, boxes, labels, CLASSES)
    dets = []
    for b, l in zip(boxes, labels):
        keep = rng.random(len(b)) < 0.8  # some misses
        noisy = b[keep] + rng.normal(0, 4, b[keep].shape)
        fp = np.c_[rng.uniform(0, 60, (2, 2)), rng.uniform(60, 100, (2, 2))]  # false positives
        dets.append(ImageDetections(np.r_[noisy, fp].astype(np.float32), rng.uniform(0, 1, len(noisy) + 2),
                                    np.r_[l[keep], rng.integers(0, 3, 2)]))
    return ids, boxes, labels, gt, dets


def _reference(gt: dict, results: list[dict], img_ids=None) -> np.ndarray:
    with contextlib.redirect_stdout(io.StringIO()):
        c = COCO()
        c.dataset = json.loads(json.dumps(gt))
        c.createIndex()
        ev = COCOeval(c, c.loadRes(results), "bbox")
        if img_ids is not None:
            ev.params.imgIds = img_ids
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev.stats


def test_map_equals_pycocotools_summarize_overall_and_on_subsets():
    ids, _, _, gt, dets = _case()
    res = results_list(ids, dets)
    scorer = CocoScorer(gt, res)
    ref = _reference(gt, res)
    st = scorer.stats()
    assert 0.05 < st["map50"] < 0.95  # a non-trivial case
    assert st["map"] == pytest.approx(ref[0], abs=1e-12)
    assert st["map50"] == pytest.approx(ref[1], abs=1e-12)
    assert st["map75"] == pytest.approx(ref[2], abs=1e-12)
    sub = [0, 2, 3]
    ref_sub = _reference(gt, res, [ids[i] for i in sub])
    st_sub = scorer.stats(sub)
    assert st_sub["map50"] == pytest.approx(ref_sub[1], abs=1e-12)
    assert st_sub["map"] == pytest.approx(ref_sub[0], abs=1e-12)
    assert st_sub["map50"] != pytest.approx(st["map50"], abs=1e-6)


def test_per_class_ap_matches_single_category_cocoeval():
    ids, _, _, gt, dets = _case(seed=3)
    res = results_list(ids, dets)
    st = map_of(gt, res)
    for k, name in enumerate(CLASSES):
        with contextlib.redirect_stdout(io.StringIO()):
            c = COCO()
            c.dataset = json.loads(json.dumps(gt))
            c.createIndex()
            ev = COCOeval(c, c.loadRes(res), "bbox")
            ev.params.catIds = [k + 1]
            ev.evaluate()
            ev.accumulate()
            ev.summarize()
        assert st["ap50_per_class"][name] == pytest.approx(ev.stats[1], abs=1e-12)


def test_perfect_and_empty_detections():
    ids, boxes, labels, gt, _ = _case(seed=1)
    perfect = [ImageDetections(b, np.ones(len(b)), l) for b, l in zip(boxes, labels)]
    st = map_of(gt, results_list(ids, perfect))
    assert st["map50"] == pytest.approx(1.0) and st["map"] == pytest.approx(1.0)
    empty = map_of(gt, [])
    assert empty["map50"] == 0.0 and empty["map"] == 0.0


def test_class_without_ground_truth_is_none_not_zero():
    gt = ground_truth_dict([1, 2], [(50, 50)] * 2, [np.array([[1, 1, 20, 20]], np.float32)] * 2,
                           [np.array([0])] * 2, CLASSES)
    dets = [ImageDetections(np.array([[1, 1, 20, 20], [5, 5, 30, 30]], np.float32), np.array([0.9, 0.8]),
                            np.array([0, 1]))] * 2
    st = map_of(gt, results_list([1, 2], dets))
    assert st["ap50_per_class"]["person"] == pytest.approx(1.0)
    assert st["ap50_per_class"]["car"] is None and st["ap50_per_class"]["bicycle"] is None
    assert st["map50"] == pytest.approx(1.0)  # classes without ground truth do not count, as in COCO


def test_bootstrap_is_seeded_and_brackets_the_estimate():
    ids, _, _, gt, dets = _case(seed=2, n_images=12)
    scorer = CocoScorer(gt, results_list(ids, dets))
    a = scorer.bootstrap(n=60, seed=5)
    assert a == scorer.bootstrap(n=60, seed=5)
    assert a != scorer.bootstrap(n=60, seed=6)
    lo, hi = a
    assert 0.0 <= lo < hi <= 1.0
    assert lo <= scorer.stats()["map50"] <= hi


def test_paired_interval_is_tighter_than_two_intervals_and_exact_for_a_copy():
    """Two runs on the same images share their bootstrap draws: a constant gap has a zero-width
    paired interval, and a small real gap shows where the two marginal intervals overlap."""
    ids, _, _, gt, dets = _case(seed=3, n_images=30)
    a = CocoScorer(gt, results_list(ids, dets))
    worse = [ImageDetections(d.boxes, d.scores * (0.5 if k % 3 == 0 else 1.0), d.classes) for k, d in enumerate(dets)]
    b = CocoScorer(gt, results_list(ids, worse))
    va, vb = a.bootstrap_values(n=80, seed=1), b.bootstrap_values(n=80, seed=1)
    assert paired_interval(va, va) == (0.0, 0.0)
    lo, hi = paired_interval(va, vb)
    (alo, ahi), (blo, bhi) = a.bootstrap(n=80, seed=1), b.bootstrap(n=80, seed=1)
    assert hi - lo < min(ahi - alo, bhi - blo)
    delta = a.stats()["map50"] - b.stats()["map50"]
    assert lo <= delta <= hi


def test_written_detections_load_in_pycocotools(tmp_path):
    ids, _, _, gt, dets = _case(seed=4)
    path = write_detections(tmp_path / "dets.json", ids, dets)
    rows = json.loads(path.read_text())
    assert {r["image_id"] for r in rows} <= set(ids)
    assert set(rows[0]) == {"image_id", "category_id", "bbox", "score"}
    ref = _reference(gt, rows)
    assert map_of(gt, results_list(ids, dets))["map50"] == pytest.approx(ref[1], abs=1e-3)


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_map50_only_scorer_equals_the_full_evaluation(seed):
    """The epoch and gate scorer matches one IoU threshold and area only: its mAP@0.5, per-class
    AP@0.5 and bootstrap draws are the full evaluation's, on the whole set and on subsets."""
    ids, _, _, gt, dets = _case(seed=seed, n_images=10)
    res = results_list(ids, dets)
    full, fast = CocoScorer(gt, res), CocoScorer(gt, res, map50_only=True)
    assert fast.ev.params.iouThrs.tolist() == [0.5] and fast.ev.params.areaRngLbl == ["all"]
    for sub in (None, [0, 2, 3], [1, 1, 4, 9]):
        a, b = full.stats(sub), fast.stats(sub)
        assert b["map50"] == a["map50"] and b["ap50_per_class"] == a["ap50_per_class"]
        assert b["map75"] is None and b["map"] is None
    assert fast.bootstrap_values(n=20, seed=1) == full.bootstrap_values(n=20, seed=1)
    assert CocoScorer(gt, [], map50_only=True).stats()["map50"] == full.__class__(gt, []).stats()["map50"]
