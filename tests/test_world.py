"""Synthetic world: determinism, box validity, coverage, contrast ordering, datasets on disk."""
from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pytest

from scenarios.errors import DataError
from scenarios.sample import DEFAULT_CLASSES
from scenarios.scenes import SCENES, scene_names
from scenarios.stats import box_contrasts, contrast_table
from scenarios.world import render_dataset, render_sample


def png_hash(*imgs) -> str:
    h = hashlib.sha256()
    for im in imgs:
        h.update(cv2.imencode(".png", im)[1].tobytes())
    return h.hexdigest()


def test_scene_table_has_required_scenes():
    for name in ("day", "night", "overcast", "fog", "snow"):
        assert name in SCENES and SCENES[name].name == name
    assert scene_names() == list(SCENES)


def test_same_arguments_same_bytes_and_seeds_differ():
    a = render_sample("fog", 5, 96)
    b = render_sample("fog", 5, 96)
    c = render_sample("fog", 6, 96)
    assert png_hash(a.rgb, a.x) == png_hash(b.rgb, b.x)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert png_hash(a.rgb, a.x) != png_hash(c.rgb, c.x)


@pytest.mark.parametrize("modality", ["thermal", "gated"])
def test_boxes_valid_and_shapes(modality):
    n_boxes = 0
    for i, scene in enumerate(scene_names()):
        s = render_sample(scene, i, 80, modality=modality)
        assert s.rgb.shape == (80, 80, 3) and s.rgb.dtype == np.uint8
        assert s.x.shape == (80, 80) and s.x.dtype == np.uint8
        assert s.scene == scene
        b = s.boxes
        assert b.dtype == np.float32 and b.shape[1] == 4
        assert (b[:, 0] >= 0).all() and (b[:, 1] >= 0).all()
        assert (b[:, 2] <= 80).all() and (b[:, 3] <= 80).all()
        assert (b[:, 2] > b[:, 0]).all() and (b[:, 3] > b[:, 1]).all()
        assert s.labels.dtype == np.int64 and set(s.labels.tolist()) <= {0, 1, 2}
        n_boxes += len(b)
    assert n_boxes >= 2 * len(scene_names())  # enough objects per image to learn from


def test_classes_and_objects_per_image():
    counts = np.zeros(3, int)
    per_image = []
    for i in range(24):
        s = render_sample("day", 100 + i, 128)
        counts += np.bincount(s.labels, minlength=3)
        per_image.append(len(s.labels))
    assert (counts > 0).all(), counts
    assert 2.5 <= np.mean(per_image) <= 8, per_image


def test_configurable_classes_and_bad_input():
    s = render_sample("day", 3, 96, classes=("car",), density=6)
    assert len(s.labels) > 0 and set(s.labels.tolist()) == {0}
    with pytest.raises(DataError, match="unknown scene 'moon'.*day"):
        render_sample("moon", 0, 64)
    with pytest.raises(DataError, match="unknown class"):
        render_sample("day", 0, 64, classes=("unicorn",))
    with pytest.raises(DataError, match="modality"):
        render_sample("day", 0, 64, modality="lidar")
    with pytest.raises(DataError, match="size"):
        render_sample("day", 0, 8)


def test_boxes_mark_objects_in_both_modalities():
    """Inside a box the images differ from the surround in at least one modality: a box is
    never placed on empty background."""
    s = render_sample("dusk", 9, 128)
    c = np.maximum(box_contrasts(s.rgb, s.boxes), box_contrasts(s.x, s.boxes))
    assert len(c) and np.nanmin(c) > 0.05


def test_each_modality_wins_somewhere():
    t = contrast_table(["day", "night", "fog"], per_scene=10, size=96, seed=3)
    assert t["day"]["rgb"] > 1.5 * t["day"]["x"], t
    assert t["night"]["x"] > 1.3 * t["night"]["rgb"], t
    assert t["fog"]["x"] > 2.0 * t["fog"]["rgb"], t
    assert t["day"]["winner"] == "rgb" and t["night"]["winner"] == "x"
    g = contrast_table(["night"], per_scene=6, size=96, seed=3, modality="gated")
    assert g["night"]["x"] > 1.3 * g["night"]["rgb"], g  # active illumination sees in the dark


def test_render_dataset_splits_coco_and_no_shared_frames(tmp_path):
    from pycocotools.coco import COCO

    out = render_dataset(tmp_path / "ds", ["day", "night"], 10, size=64, seed=4,
                         splits={"train": 0.7, "val": 0.2, "test": 0.1})
    coco = json.loads((out / "annotations.json").read_text())
    assert coco["info"]["modality"] == "thermal" and coco["info"]["scenes"] == ["day", "night"]
    assert [c["name"] for c in coco["categories"]] == list(DEFAULT_CLASSES)
    splits = [im["split"] for im in coco["images"]]
    assert splits.count("train") == 14 and splits.count("val") == 4 and splits.count("test") == 2
    hashes = {png_hash(cv2.imread(str(out / "rgb" / im["file_name"]))) for im in coco["images"]}
    assert len(hashes) == len(coco["images"])
    for a in coco["annotations"]:
        assert a["iscrowd"] == 0 and a["area"] > 0 and 1 <= a["category_id"] <= 3
    c = COCO(str(out / "annotations.json"))
    assert len(c.getImgIds()) == 20 and len(c.getAnnIds()) == len(coco["annotations"])
    # same call, same bytes
    out2 = render_dataset(tmp_path / "ds2", ["day", "night"], 10, size=64, seed=4,
                          splits={"train": 0.7, "val": 0.2, "test": 0.1})
    for im in coco["images"][:3]:
        for sub in ("rgb", "x"):
            assert (out / sub / im["file_name"]).read_bytes() == (out2 / sub / im["file_name"]).read_bytes()


def test_render_dataset_is_atomic_and_validates_first(tmp_path):
    def boom(done, total, info):
        if done == 3:
            raise RuntimeError("crash")

    with pytest.raises(RuntimeError):
        render_dataset(tmp_path / "ds", ["day"], 6, size=48, progress=boom)
    assert list(tmp_path.iterdir()) == []  # no half dataset, no temp folder left
    with pytest.raises(DataError):
        render_dataset(tmp_path / "ds", ["day", "nope"], 2, size=48)
    with pytest.raises(DataError, match="split"):
        render_dataset(tmp_path / "ds", ["day"], 2, size=48, splits={"train": 0.5, "val": 0.2})
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("x")
    with pytest.raises(DataError, match="not empty"):
        render_dataset(tmp_path / "full", ["day"], 1, size=48)
    assert [p.name for p in (tmp_path / "full").iterdir()] == ["keep.txt"]
