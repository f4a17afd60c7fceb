"""Where a job's boxes come from: ground truth, imported annotations, or pseudo-labels kept when
confident and (optionally) when they persist into a neighbouring frame."""
from __future__ import annotations

import json

import numpy as np

from adapt.job.labels import ground_truth, match_counts, pseudo_labels, pseudo_quality
from adapt.agent.worker import work
from memory.frames import Frame
from memory.store import Store
from test_job import requeue_with

A = [10.0, 10.0, 30.0, 40.0]
B = [40.0, 5.0, 60.0, 20.0]


def frame(i: int, dets=(), drive: str | None = "d", index: int | None = None, labels=None, annotations=None) -> Frame:
    """A logged frame whose detections are (box, score, class) triples."""
    det = {"boxes": [d[0] for d in dets], "scores": [d[1] for d in dets], "classes": [d[2] for d in dets]}
    return Frame(i, drive, i if index is None else index, i / 10, "day", None, 0.0, True, "agnostic", None, None,
                 64, 64, det, labels, "fog", 0.0, annotations=annotations)


def test_threshold_without_stability():
    (boxes, classes), = pseudo_labels([frame(0, [(A, 0.9, 1), (B, 0.3, 0)])], 0.5, stable=False)
    assert boxes.tolist() == [A] and classes.tolist() == [1]
    (boxes, classes), = pseudo_labels([frame(0, [(A, 0.9, 1), (B, 0.3, 0)])], 0.2, stable=False)
    assert len(boxes) == 2 and boxes.dtype == np.float32 and classes.dtype == np.int64


def test_a_one_frame_false_positive_is_dropped():
    shifted = [A[0] + 1, A[1] + 1, A[2] + 1, A[3] + 1]  # the same object, moved a pixel (IoU ~0.9)
    frames = [frame(0, [(A, 0.9, 1)]), frame(1, [(shifted, 0.8, 1), (B, 0.95, 0)]), frame(2, [(A, 0.7, 1)])]
    out = pseudo_labels(frames, 0.5, stable=True, iou=0.5)
    assert [len(b) for b, _ in out] == [1, 1, 1]
    assert out[1][0].tolist() == [shifted] and out[1][1].tolist() == [1]  # B seen once: gone
    # without the stability filter it stays
    assert len(pseudo_labels(frames, 0.5, stable=False)[1][0]) == 2


def test_stability_needs_the_same_class_and_overlap():
    frames = [frame(0, [(A, 0.9, 1)]), frame(1, [(A, 0.9, 2)])]  # same place, other class
    assert [len(b) for b, _ in pseudo_labels(frames, 0.5)] == [0, 0]
    far = [frame(0, [(A, 0.9, 1)]), frame(1, [(B, 0.9, 1)])]  # same class, no overlap
    assert [len(b) for b, _ in pseudo_labels(far, 0.5)] == [0, 0]
    weak = [frame(0, [(A, 0.9, 1)]), frame(1, [(A, 0.4, 1)])]  # the neighbour's box is under threshold
    assert [len(b) for b, _ in pseudo_labels(weak, 0.5)] == [0, 0]


def test_frames_far_apart_or_of_another_drive_are_not_neighbours():
    apart = [frame(0, [(A, 0.9, 1)]), frame(1, [(B, 0.9, 0)], index=50)]
    assert [len(b) for b, _ in pseudo_labels(apart, 0.5)] == [1, 1]  # nothing to check against: kept
    other = [frame(0, [(A, 0.9, 1)]), frame(1, [(B, 0.9, 0)], drive="e")]
    assert [len(b) for b, _ in pseudo_labels(other, 0.5)] == [1, 1]


def test_match_counts_is_one_to_one_within_a_class():
    gt = (np.array([A, B], np.float32), np.array([1, 0]))
    twice = (np.array([A, A, B], np.float32), np.array([1, 1, 1]))  # A found twice, B with the wrong class
    assert match_counts(twice, gt) == (1, 2, 1)
    assert match_counts((np.zeros((0, 4), np.float32), np.zeros(0, np.int64)), gt) == (0, 0, 2)


def test_pseudo_quality_against_the_streams_ground_truth():
    lab = {"boxes": [A, B], "labels": [1, 0]}
    frames = [frame(k, [(A, 0.9, 1), (B, 0.35, 0)], labels=lab) for k in range(3)]
    q = pseudo_quality(frames, stable=True, thresholds=(0.3, 0.5))
    assert q["0.3"] == {"precision": 1.0, "recall": 1.0, "boxes": 6}
    assert q["0.5"] == {"precision": 1.0, "recall": 0.5, "boxes": 3}
    assert pseudo_quality([frame(0, [(A, 0.9, 1)])]) is None  # no ground truth: no evidence


def test_ground_truth_and_annotations():
    f = frame(0, labels={"boxes": [A, B], "labels": [0, 2]}, annotations={"boxes": [B], "labels": [1]})
    boxes, labels = ground_truth(f)
    assert boxes.shape == (2, 4) and labels.tolist() == [0, 2]
    boxes, labels = ground_truth(f, "annotations")
    assert boxes.tolist() == [B] and labels.tolist() == [1]
    empty = ground_truth(frame(1, labels={"boxes": [], "labels": []}))
    assert empty[0].shape == (0, 4) and empty[1].shape == (0,)
    assert ground_truth(frame(2)) is None and ground_truth(frame(2), "annotations") is None


def test_export_label_import_then_a_job_trains_on_the_imported_boxes(agent_copy, tmp_path):
    with Store.open(agent_copy, create=False) as st:
        (cand,) = st.candidates.list()
        out = st.candidates.export(cand.id, tmp_path / "export")
        coco = json.loads((out / "annotations.json").read_text())
        assert len(coco["images"]) == cand.count
        # the "labeller": one person box per frame, nothing like the stream's ground truth
        coco["annotations"] = [{"id": k + 1, "image_id": img["id"], "category_id": 1, "bbox": [5, 6, 20, 30],
                                "area": 600, "iscrowd": 0} for k, img in enumerate(coco["images"])]
        (out / "annotations.json").write_text(json.dumps(coco))
        assert st.candidates.import_labels(cand.id, out / "annotations.json") == cand.count
    jid = requeue_with(agent_copy, labels="import")
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "done"}]
    labels = json.loads((agent_copy / "jobs" / str(jid) / "labels.json").read_text())
    assert labels["source"] == "import" and len(labels["rows"]) == cand.count
    for r in labels["rows"]:
        assert r["boxes"] == [[5.0, 6.0, 25.0, 36.0]] and r["labels"] == [0]
    with Store.open(agent_copy, create=False) as st:
        job = st.jobs.get(jid)
        assert job.metrics["labels"] == "import" and job.metrics["boxes"] == cand.count
        assert [e.name for e in st.bank.active()] == [f"new-{jid}"]


def test_pseudo_labels_from_an_untrained_detector_fail_the_job(agent_copy):
    """Its detections are far under the threshold: a job must not train (and gate) on no boxes."""
    jid = requeue_with(agent_copy, labels="pseudo", pseudo_threshold=0.99)
    assert work(agent_copy, once=True, device="cpu") == [{"id": jid, "status": "failed"}]
    with Store.open(agent_copy, create=False) as st:
        assert "no pseudo boxes" in st.jobs.get(jid).error and st.bank.list() == []
    assert not (agent_copy / "jobs" / str(jid) / "labels.json").exists()
