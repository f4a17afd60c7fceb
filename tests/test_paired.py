"""Paired-COCO writer and reader: round trip, ordering, splits, and every bad-input kind."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from scenarios.dataset import PairDataset
from scenarios.errors import DataError
from scenarios.paired import PairedDataset, write_paired
from scenarios.sample import Sample


def make(name, w=40, h=30, boxes=((2, 3, 12, 20),), labels=(1,), scene="day", drive=None,
         frame_index=None, tracks=None, value=0):
    rgb = np.full((h, w, 3), value, np.uint8)
    rgb[..., 0] = 200  # red channel: checks RGB order survives the round trip
    return Sample(name=name, rgb=rgb, x=np.full((h, w), value + 7, np.uint8),
                  boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
                  labels=np.asarray(labels, np.int64), scene=scene, drive=drive,
                  frame_index=frame_index, time=None if frame_index is None else frame_index / 10,
                  track_ids=None if tracks is None else np.asarray(tracks, np.int64))


@pytest.fixture
def root(tmp_path):
    samples = [make("b", value=1), make("a", value=2, boxes=(), labels=()),
               make("c", value=3, labels=(0,), scene="night")]
    return write_paired(tmp_path / "ds", samples, ["person", "car"], {"k": 1},
                        splits=["train", "val", "train"])


def test_round_trip(root):
    ds = PairedDataset(root)
    assert isinstance(ds, PairDataset)
    assert ds.class_names == ["person", "car"] and len(ds) == 3
    assert [i.name for i in ds.infos] == ["a", "b", "c"]  # ordered by file name
    assert ds.scenes == ["day", "night"] and ds.info == {"k": 1}
    s = ds.load(1)
    assert s.name == "b" and s.rgb.shape == (30, 40, 3) and s.x.shape == (30, 40)
    assert s.rgb[0, 0].tolist() == [200, 1, 1] and s.x[0, 0] == 8
    np.testing.assert_allclose(s.boxes, [[2, 3, 12, 20]])
    assert s.boxes.dtype == np.float32 and s.labels.tolist() == [1] and s.labels.dtype == np.int64
    assert ds.load(0).boxes.shape == (0, 4)
    assert ds.indices(split="train") == [1, 2]
    assert [i.name for i in PairedDataset(root, split="train").infos] == ["b", "c"]
    from pycocotools.coco import COCO

    assert len(COCO(str(root / "annotations.json")).getAnnIds()) == 2


def test_drive_order_and_tracks(tmp_path):
    samples = [make(f"d_{i}", drive="d", frame_index=i, tracks=[7]) for i in (2, 0, 1)]
    root = write_paired(tmp_path / "dr", samples, ["person", "car"])
    ds = PairedDataset(root)
    assert [i.frame_index for i in ds.infos] == [0, 1, 2]
    s = ds.load(2)
    assert s.drive == "d" and s.frame_index == 2 and s.track_ids.tolist() == [7]
    assert s.time == pytest.approx(0.2)


def test_three_channel_x_is_read_as_grey(root):
    x = cv2.imread(str(root / "x" / "b.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(root / "x" / "b.png"), cv2.cvtColor(x, cv2.COLOR_GRAY2BGR))
    s = PairedDataset(root).load(1)
    assert s.x.shape == (30, 40) and s.x[0, 0] == 8


def edit_json(root, fn):
    p = root / "annotations.json"
    d = json.loads(p.read_text())
    fn(d)
    p.write_text(json.dumps(d))


def test_missing_partner(root):
    (root / "x" / "c.png").unlink()
    with pytest.raises(DataError, match=r"x/c\.png: missing partner"):
        PairedDataset(root)


def test_size_mismatch(root):
    cv2.imwrite(str(root / "x" / "a.png"), np.zeros((10, 10), np.uint8))
    ds = PairedDataset(root)
    with pytest.raises(DataError, match=r"x/a\.png: size 10x10 does not match rgb 40x30"):
        ds.load(0)


def test_unreadable_image(root):
    (root / "rgb" / "a.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match=r"rgb/a\.png: unreadable image"):
        PairedDataset(root).load(0)


def test_box_outside_image(root):
    edit_json(root, lambda d: d["annotations"][0].update(bbox=[30, 3, 20, 5]))
    with pytest.raises(DataError, match=r"annotations\.json: box .* outside"):
        PairedDataset(root)


def test_unknown_category(root):
    edit_json(root, lambda d: d["annotations"][0].update(category_id=9))
    with pytest.raises(DataError, match="unknown category id 9"):
        PairedDataset(root)


def test_malformed_json(root):
    (root / "annotations.json").write_text("{not json")
    with pytest.raises(DataError, match=r"annotations\.json: malformed json"):
        PairedDataset(root)


def test_missing_annotations(tmp_path):
    with pytest.raises(DataError, match="annotation file not found"):
        PairedDataset(tmp_path)


def test_errors_are_one_line(root):
    (root / "annotations.json").write_text("[1, 2")
    with pytest.raises(DataError) as e:
        PairedDataset(root)
    assert "\n" not in str(e.value)


def test_writer_refuses_non_empty_and_replaces_with_force(root, tmp_path):
    with pytest.raises(DataError, match="not empty"):
        write_paired(root, [make("z")], ["person", "car"], force=False)
    assert len(PairedDataset(root)) == 3
    write_paired(root, [make("z")], ["person", "car"], force=True)
    assert [i.name for i in PairedDataset(root).infos] == ["z"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temp or old folder left


def test_writer_crash_leaves_old_dataset(root, tmp_path):
    def gen():
        yield make("q")
        raise RuntimeError("crash")

    with pytest.raises(RuntimeError):
        write_paired(root, gen(), ["person", "car"], force=True)
    assert len(PairedDataset(root)) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    shutil.rmtree(root)
