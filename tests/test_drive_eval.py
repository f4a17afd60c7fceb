"""mAP of logged drive detections: the scorer sees what the agent detected, per group."""
import numpy as np

from adapt.study.drive_eval import drive_map50
from memory.frames import Frame

BOXES = [[10, 10, 40, 40], [50, 50, 90, 80]]


def _frame(i, scene, dets, flagged=False, labelled=True):
    labels = {"boxes": BOXES, "labels": [0, 1]} if labelled else None
    return Frame(i, "d", i, float(i), scene, None, 0.0, flagged, "agnostic", None, None, None, None,
                 dets, labels, scene, 0.0)


def test_perfect_and_empty_detections_score_one_and_zero_per_group():
    perfect = {"boxes": BOXES, "scores": [0.9, 0.8], "classes": [0, 1]}
    shifted = {"boxes": (np.asarray(BOXES) + 60).tolist(), "scores": [0.9, 0.8], "classes": [0, 1]}
    frames = ([_frame(i, "day", perfect) for i in range(4)] + [_frame(4 + i, "fog", shifted) for i in range(4)]
              + [_frame(8, "fog", None), _frame(9, "fog", perfect, labelled=False)])
    res = drive_map50(frames, ["car", "person"], n_boot=20)
    assert res["day"]["map50"] == 1.0 and res["day"]["frames"] == 4 and res["day"]["ci95"] == [1.0, 1.0]
    assert res["fog"]["map50"] == 0.0 and res["fog"]["frames"] == 5  # the unlabelled frame is not scored
    assert res["all"]["frames"] == 9 and 0.0 < res["all"]["map50"] < 1.0
    by_state = drive_map50(frames, ["car", "person"], group=lambda f: "unknown" if f.flagged else "known", n_boot=0)
    assert set(by_state) == {"known", "all"} and by_state["known"]["ci95"] is None
    assert drive_map50([_frame(0, "day", perfect, labelled=False)], ["car", "person"]) == {}
