"""Late fusion (the `late` mode): Bayes' rule on overlapping boxes of the two modalities, one box
per object, unmatched boxes kept; predict and evaluate give the same detections."""
from __future__ import annotations

import numpy as np
import pytest

from detector.late import bayes_fuse, late_fusion
from detector.model import Detections


def _d(boxes, scores, classes) -> Detections:
    return Detections(np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(scores, np.float32),
                      np.asarray(classes, np.int64))


def test_bayes_rule_multiplies_the_odds_over_the_prior():
    assert bayes_fuse([0.8]) == pytest.approx(0.8)
    assert bayes_fuse([0.8, 0.8]) == pytest.approx(16 / 17)  # odds 4 x 4
    assert bayes_fuse([0.5, 0.3]) == pytest.approx(0.3)  # a 0.5 is no evidence at prior 0.5
    assert bayes_fuse([0.3, 0.3], prior=0.1) > 0.3  # against a low prior two weak votes are strong


def test_overlapping_boxes_of_one_class_become_one_object():
    rgb = _d([[0, 0, 10, 10], [50, 50, 60, 60]], [0.8, 0.6], [1, 1])
    x = _d([[1, 1, 11, 11], [0, 0, 10, 10], [80, 80, 90, 90]], [0.8, 0.7, 0.4], [1, 0, 2])
    out = late_fusion(rgb, x)
    assert len(out) == 4  # one fused car, the other RGB car, x's person on the same spot, x's bicycle
    top = int(np.argmax(out.scores))
    assert out.scores[top] == pytest.approx(16 / 17) and out.classes[top] == 1
    assert out.boxes[top] == pytest.approx([0.5, 0.5, 10.5, 10.5])  # score-weighted mean of the two
    assert sorted(out.scores.tolist()) == pytest.approx([0.4, 0.6, 0.7, 16 / 17])
    assert list(out.scores) == sorted(out.scores, reverse=True)
    assert len(late_fusion(_d([], [], []), _d([], [], []))) == 0
    flat = late_fusion(_d([[5, 5, 5, 9]], [0.3], [0]), _d([], [], []))  # zero area: IoU 0/0 even with itself
    assert flat.scores.tolist() == pytest.approx([0.3]) and flat.boxes.tolist() == [[5, 5, 5, 9]]
    assert late_fusion(rgb, _d([], [], [])).scores.tolist() == pytest.approx([0.8, 0.6])


def test_predict_and_evaluate_run_late_as_the_fusion_of_both_branches(agent_world):
    from detector.checkpoint import load_models
    from detector.data import make_batch, prepare
    from detector.evaluate import evaluate, run_modes
    from scenarios.paired import PairedDataset

    model = load_models(agent_world.models)
    ds = PairedDataset(agent_world.stills)
    ps = prepare(ds, ds.indices(split="test")[:4], model.image_size)
    got = run_modes(model, ps, ["rgb", "x", "late"], batch_size=4)["detections"]
    b = make_batch(ps, range(4))
    pred = model.predict(b.rgb, b.x, mode="late", img_scale=b.target["img_scale"])
    for k in range(4):
        want = late_fusion(got["rgb"][k], got["x"][k], max_det=model.x.config.max_det_per_image)
        assert np.array_equal(got["late"][k].scores, want.scores) and np.allclose(pred[k].scores, want.scores)
    res = evaluate(model, ds, ["x", "late", "agnostic"], split="test")
    assert "late" in res["map50"] and "agnostic-late" in res["diff_map50"]
