"""The learning curve's label arms: pseudo-labels from a teacher that is neither rival replace the
buffer's boxes (in input pixels, above the threshold), the teacher's quality is measured against
the boxes it replaced, and the table keeps the arms apart."""
from __future__ import annotations

import numpy as np

import adapt.study.exposure as exposure
from adapt.study.exposure_plot import kept_label, table
from detector.data import PreparedSet
from detector.model import Detections


def _prepared(boxes: list[np.ndarray], scale: float = 0.5) -> PreparedSet:
    n = len(boxes)
    return PreparedSet(64, np.zeros((n, 64, 64, 3), np.uint8), np.zeros((n, 64, 64), np.uint8),
                       [np.asarray(b, np.float32).reshape(-1, 4) for b in boxes],
                       [np.zeros(len(b), np.int64) for b in boxes], np.full(n, scale, np.float32),
                       np.full((n, 2), 128), np.arange(1, n + 1), ["fog"] * n, [f"f{i}" for i in range(n)],
                       ["person"])


def test_pseudo_labels_replace_the_buffers_boxes(monkeypatch):
    gt = [[[10, 10, 20, 20]], [[30, 30, 40, 40]]]  # input pixels (scale 0.5 of 128-px originals)
    dets = [Detections(np.array([[20, 20, 40, 40], [80, 80, 100, 100]], np.float32), np.array([0.9, 0.2], np.float32),
                       np.array([0, 0])),  # original pixels: the first is gt[0] exactly; the second is under 0.3
            Detections(np.array([[0, 0, 8, 8]], np.float32), np.array([0.7], np.float32), np.array([0]))]
    seen = {}

    def fake_run_modes(model, ps, modes):
        seen["modes"] = list(modes)
        return {"detections": {modes[0]: dets}}

    monkeypatch.setattr(exposure, "run_modes", fake_run_modes)
    ps = _prepared(gt)
    out, q = exposure.pseudo_labelled(object(), ps)
    assert seen["modes"] == [exposure.TEACHER] and exposure.TEACHER not in ("agnostic", "x-adapter")
    np.testing.assert_allclose(out.boxes[0], [[10, 10, 20, 20]])  # scaled to input pixels, 0.2 dropped
    np.testing.assert_allclose(out.boxes[1], [[0, 0, 4, 4]])
    assert [len(v) for v in out.labels] == [1, 1]
    assert q == {"precision": 0.5, "recall": 0.5, "boxes": 2}  # one of two right, one of two gt found
    np.testing.assert_allclose(ps.boxes[1], [[30, 30, 40, 40]])  # the ground-truth set is left as it was


def test_the_mean_teacher_follows_the_student_and_relabels_before_each_epoch(monkeypatch):
    import torch

    student = torch.nn.Linear(2, 1, bias=False)
    student.weight.data.fill_(0.0)
    gt = _prepared([[[10, 10, 20, 20]]])
    train = _prepared([[]])
    seen = []

    def fake_detections(model, ps, branch):
        seen.append((round(model.weight.flatten()[0].item(), 4), branch, ps is gt))
        return [Detections(np.array([[20, 20, 40, 40]], np.float32), np.array([0.9], np.float32), np.array([0]))]

    monkeypatch.setattr(exposure, "branch_detections", fake_detections)
    teacher = exposure.MeanTeacher(student, [student.weight], train, gt, momentum=0.5)
    teacher(0, 0)  # the first step: nothing to follow yet, and epoch 0 keeps the starting labels
    assert seen == [] and len(train.boxes[0]) == 0
    student.weight.data.fill_(1.0)
    teacher(0, 1)
    assert teacher.model.weight.flatten()[0].item() == 0.5 and seen == []
    teacher(1, 0)  # follows the student (0.75), then labels the train block with that teacher
    assert seen == [(0.75, "x", True)]
    np.testing.assert_allclose(train.boxes[0], [[10, 10, 20, 20]])  # in input pixels, as pseudo_labelled's
    assert teacher.quality == [{"epoch": 1, "precision": 1.0, "recall": 1.0, "boxes": 1}]
    assert student.weight.flatten()[0].item() == 1.0 and len(gt.boxes[0]) == 1  # student and gt untouched


def test_the_mean_teacher_arm_is_refused_for_variants_without_one():
    import pytest

    from scenarios.errors import DataError

    assert exposure.resolve_exposure_labels("gt,mean-teacher") == ("gt", "mean-teacher")
    assert exposure.resolve_exposure_labels("both") == ("gt", "pseudo")
    with pytest.raises(DataError, match="--labels 'teacher' unknown"):
        exposure.resolve_exposure_labels("gt,teacher")
    with pytest.raises(DataError, match="no mean teacher"):
        exposure.check_labels(("mean-teacher",), ["x-bn+set", "set"])
    assert exposure.check_labels(("mean-teacher",), ["x-bn+set"]) == ("mean-teacher",)


def test_a_label_arm_outside_gt_and_pseudo_is_refused():
    import pytest

    from scenarios.errors import DataError

    with pytest.raises(DataError, match="label arms"):
        exposure.learning_curve(None, None, None, "fog", [150], ["x-bn+set"], labels=("teacher",))


def test_the_table_keeps_the_label_arms_apart():
    row = {"exposure": 600, "drives": 4, "train": 464, "val": 120, "variant": "x-bn+set", "mode": "fixed:new",
           "map50": 0.5, "ci95": [0.4, 0.6], "vs_fallback": {"delta": 0.05, "ci95": [0.01, 0.09]},
           "vs_x_adapter": None, "x_alone": 0.5, "params": 10, "params_pct": 0.1}
    run = {"scene": "fog", "split": "test", "base": {"x": 0.5, "rgb": 0.1, "late": 0.5, "x-adapter": 0.4,
                                                      "agnostic": 0.45}, "rows": [row, {**row, "labels": "pseudo"}]}
    text = table([run])
    assert "minus agnostic" in text  # the late rule is not taken for the fallback
    assert "| x-bn+set |" in text and "| x-bn+set, pseudo-labels |" in text
    assert "**+0.050 [+0.010, +0.090]**" in text


def test_what_a_job_kept_is_said_apart_from_a_plain_copy():
    assert kept_label({"accepted": False, "adopted": None, "kept": "trained"}) == "rejected"
    assert kept_label({"accepted": True, "adopted": "x-adapter", "kept": "trained"}) == "kept a copy of x-adapter"
    assert kept_label({"accepted": True, "adopted": "trained", "kept": "trained"}) == "kept the trained module"
    assert (kept_label({"accepted": True, "adopted": "trained", "kept": "x-adapter"})
            == "kept x-adapter's set with its own trained normalisation")


def test_the_job_row_runs_the_product_job_and_scores_the_bank_on_every_scene(agent_world):
    """The job row: the buffer through the agent's own enqueue and a real job (gate open: margin
    -1), then the adapted bank on every scene's test stills at the agent's routing confidence,
    paired with the stack it started from; its log line and the table carry it."""
    import dataclasses

    from detector.checkpoint import load_models
    from scenarios.loso import get_plan
    from scenarios.paired import PairedDataset

    plan = dataclasses.replace(get_plan("tiny"), size=agent_world.size, trigger_frames=30, min_frames=10,
                               min_span_s=1.0, job_epochs=1, job={"gate_margin": -1.0, "gate_level": None,
                                                                  "val_fraction": 0.0})
    samples, drives = exposure.buffered_samples(plan, "fog", 60, 30)
    assert drives == 1 and len(samples) == 30  # every second frame of one 60-frame drive
    times = [s.time for _, s in samples]
    assert times == sorted(times) and len(set(times)) == len(times)
    world = PairedDataset(agent_world.stills)
    lines = []
    row = exposure._job_row(load_models(agent_world.models, "cpu"), agent_world.models, world, plan, "fog", 60,
                            samples, "test", drives, 1000, lines.append)
    assert row["job"]["status"] == "done" and row["job"]["accepted"] is True and row["job"]["adopted"] == "trained"
    assert row["job"]["bank"][-1].startswith("new-") and row["params"] > 0 and row["min_confidence"] == 0.8
    assert row["buffer"] == 30 and 0 < row["train"] < 30  # the job's own train block, not the whole buffer
    assert set(row["known"]) == {"day", "night"}  # every known scene paired with the stack's adaptive
    assert all(g is not None and g["ci95"] is not None for g in row["known"].values())
    assert 0 <= row["old_scene_top1"]["before"] <= 1 and 0 <= row["old_scene_top1"]["after"] <= 1
    assert sum(row["routing"].values()) == len(world.indices(scenes={"fog"}, split="test"))
    assert "| 60 | job | done (kept the trained module; " in lines[-1]
    run = {"scene": "fog", "split": "test", "base": {"x": 0.1, "rgb": 0.1, "agnostic": 0.1, "x-adapter": 0.1},
           "rows": [row]}
    text = table([run])
    assert "| job |" in text and "adapted bank" in text and "| 60 | accepted | the trained module |" in text
