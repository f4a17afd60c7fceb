"""Drives: spec loading and validation, determinism, track persistence, paired-COCO output."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from scenarios.drive import DriveSpec, Segment, iter_drive, render_drive
from scenarios.errors import DataError
from scenarios.paired import PairedDataset

DRIVES = Path(__file__).resolve().parents[1] / "scenarios" / "drives"

SPEC = {"name": "t", "seed": 3, "size": 96, "fps": 10,
        "segments": [{"scene": "day", "frames": 12}, {"scene": "fog", "frames": 12, "density": 7}]}


def spec(**kw) -> DriveSpec:
    return DriveSpec.from_dict({**SPEC, **kw})


def frames_hash(frames) -> str:
    h = hashlib.sha256()
    for f in frames:
        h.update(f.rgb.tobytes())
        h.update(f.x.tobytes())
        h.update(f.boxes.tobytes())
    return h.hexdigest()


def test_json_and_yaml_load_the_same(tmp_path):
    import yaml

    (tmp_path / "a.json").write_text(json.dumps(SPEC))
    (tmp_path / "a.yaml").write_text(yaml.safe_dump(SPEC))
    a, b = DriveSpec.load(tmp_path / "a.json"), DriveSpec.load(tmp_path / "a.yaml")
    assert a == b and a.frames == 24 and a.segments[1].density == 7.0


def test_example_specs_load():
    names = sorted(p.name for p in DRIVES.glob("*.json"))
    assert names
    for p in DRIVES.glob("*.json"):
        assert DriveSpec.load(p).frames > 0


def test_bad_specs(tmp_path):
    bad = {**SPEC, "segments": [{"scene": "day", "frames": 3}, {"scene": "mars", "frames": 3}]}
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(bad))
    with pytest.raises(DataError, match=r"bad\.json: segment 1: unknown scene 'mars' \(known: day"):
        DriveSpec.load(p)
    p.write_text("{oops")
    with pytest.raises(DataError, match="malformed drive spec"):
        DriveSpec.load(p)
    with pytest.raises(DataError, match="frames must be an integer in 1..100000"):
        spec(segments=[{"scene": "day", "frames": 0}])
    with pytest.raises(DataError, match="unknown field 'sceen'"):
        spec(segments=[{"sceen": "day", "scene": "day", "frames": 2}])
    with pytest.raises(DataError, match="fps"):
        spec(fps=-1)
    with pytest.raises(DataError, match="name"):
        spec(name="a/b")
    with pytest.raises(DataError, match="not found"):
        DriveSpec.load(tmp_path / "none.json")
    coded = DriveSpec("c", segments=[Segment("dawn", 3)])  # built in code: checked when used
    with pytest.raises(DataError, match="unknown scene 'dawn'"):
        render_drive(coded, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_same_spec_same_frames_and_metadata():
    a, b = list(iter_drive(spec())), list(iter_drive(spec()))
    assert frames_hash(a) == frames_hash(b)
    assert frames_hash(a) != frames_hash(list(iter_drive(spec(seed=4))))
    assert [f.frame_index for f in a] == list(range(24))
    assert [f.scene for f in a] == ["day"] * 12 + ["fog"] * 12
    assert all(f.drive == "t" for f in a)
    assert a[5].time == pytest.approx(0.5) and a[5].name == "t_000005"
    assert all(len(f.track_ids) == len(f.boxes) for f in a)


def test_tracks_persist_with_nearby_boxes_and_new_ones_appear():
    frames = list(iter_drive(spec(segments=[{"scene": "day", "frames": 40}])))
    matched = 0
    for prev, cur in zip(frames, frames[1:]):
        for tid, box in zip(cur.track_ids, cur.boxes):
            hit = np.nonzero(prev.track_ids == tid)[0]
            if len(hit):
                pb = prev.boxes[hit[0]]
                centre_shift = np.abs((box[:2] + box[2:]) / 2 - (pb[:2] + pb[2:]) / 2).max()
                assert centre_shift < 0.15 * 96, (tid, pb, box)
                matched += 1
    assert matched >= 30  # objects persist across consecutive frames
    first = set(frames[0].track_ids.tolist())
    later = set(np.concatenate([f.track_ids for f in frames[20:]]).tolist())
    assert later - first  # new objects appeared


def test_render_drive_writes_paired_coco(tmp_path):
    out = render_drive(spec(), tmp_path / "d")
    ds = PairedDataset(out)
    assert len(ds) == 24 and [i.frame_index for i in ds.infos] == list(range(24))
    coco = json.loads((out / "annotations.json").read_text())
    assert coco["info"]["drive"]["name"] == "t"
    assert all("track_id" in a for a in coco["annotations"])
    assert {"drive", "frame_index", "time"} <= set(coco["images"][0])
    ref = list(iter_drive(spec()))
    s = ds.load(7)
    assert s.track_ids.tolist() == ref[7].track_ids.tolist() and s.scene == "day"
    np.testing.assert_array_equal(s.rgb, ref[7].rgb)
    np.testing.assert_allclose(s.boxes, ref[7].boxes, atol=0.01)
