"""Model directories and fusion-set files: bit-exact round trip, strictness, clear errors."""
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from detector.checkpoint import add_set_file, file_sha256, load_models, load_set, save_models, save_set
from detector.config import FusionConfig
from detector.errors import ModelError
from detector.model import RGBXDetector

torch.set_num_threads(1)
SIZE = 64


def _model(fusion=None) -> RGBXDetector:
    torch.manual_seed(0)
    m = RGBXDetector.from_preset("tiny", ["car", "person", "bike"], ["day", "night"], image_size=SIZE, fusion=fusion)
    for name in ("agnostic", "day", "night", "x-adapter"):
        m.add_set(name, meta={"scene": name, "version": 1})
    with torch.no_grad():  # move away from init so a load that silently re-inits is caught
        for p in m.parameters():
            p.add_(0.01 * torch.randn_like(p))
        for name, buf in m.named_buffers():
            if "running_var" in name:
                buf.mul_(1.5)
    return m


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    m = _model()
    d = save_models(m, tmp_path_factory.mktemp("models") / "m")
    return m, d


def _images(b=3):
    g = torch.Generator().manual_seed(3)
    return torch.rand(b, 3, SIZE, SIZE, generator=g), torch.rand(b, 1, SIZE, SIZE, generator=g)


def test_layout(saved):
    _, d = saved
    names = sorted(p.relative_to(d).as_posix() for p in d.rglob("*"))
    assert names == ["classifier.json", "classifier.safetensors", "head.safetensors", "model.json", "rgb.safetensors",
                     "sets", "sets/agnostic.json", "sets/agnostic.safetensors", "sets/day.json", "sets/day.safetensors",
                     "sets/night.json", "sets/night.safetensors", "sets/x-adapter.json", "sets/x-adapter.safetensors",
                     "x.safetensors"]
    info = json.loads((d / "model.json").read_text())
    assert info["format"] == 1 and info["sets"] == ["agnostic", "day", "night", "x-adapter"]
    assert info["config"]["class_names"] == ["car", "person", "bike"] and info["config"]["preset"] == "tiny"
    s = json.loads((d / "sets" / "x-adapter.json").read_text())
    assert s["zero_rgb"] is True and s["meta"]["scene"] == "x-adapter" and "created" in s["meta"]
    assert s["sha256"] == file_sha256(d / "sets" / "x-adapter.safetensors")


def test_round_trip_is_bit_exact(saved):
    m, d = saved
    loaded = load_models(d)
    a, b = m.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert loaded.scenes == m.scenes and loaded.sets == m.sets and loaded.config == m.config
    assert loaded.bank.meta["day"]["scene"] == "day"
    rgb, x = _images()
    for mode in ("rgb", "x", "agnostic", "adaptive", "x-adapter"):
        for p, q in zip(m.predict(rgb, x, mode=mode, min_confidence=0.0), loaded.predict(rgb, x, mode=mode, min_confidence=0.0)):
            assert np.array_equal(p.boxes, q.boxes) and np.array_equal(p.scores, q.scores)
            assert np.array_equal(p.classes, q.classes) and np.array_equal(p.scene_probs, q.scene_probs)
            assert p.set_name == q.set_name
    assert not any(p.requires_grad for p in loaded.parameters())


def test_grown_classifier_and_trained_head_round_trip(tmp_path):
    m = _model(FusionConfig(head="trained", block="eca"))
    m.grow_classifier("fog")
    loaded = load_models(save_models(m, tmp_path / "m"))
    assert loaded.scenes == ["day", "night", "fog"] and loaded.config.fusion.head == "trained"
    pooled = torch.randn(2, m.pooled_dim)
    assert torch.equal(m.classify(pooled), loaded.classify(pooled))


def test_missing_part_is_one_clear_line(saved, tmp_path):
    import shutil

    _, d = saved
    broken = tmp_path / "b"
    shutil.copytree(d, broken)
    (broken / "classifier.safetensors").unlink()
    with pytest.raises(ModelError, match=r"classifier\.safetensors: missing") as e:
        load_models(broken)
    assert "\n" not in str(e.value)
    (broken / "sets" / "day.safetensors").unlink()
    shutil.copy(d / "classifier.safetensors", broken / "classifier.safetensors")
    with pytest.raises(ModelError, match="fusion set 'day' listed in model.json is missing"):
        load_models(broken)
    with pytest.raises(ModelError, match="models directory not found"):
        load_models(tmp_path / "nowhere")


def test_wrong_shape_and_newer_version(saved, tmp_path):
    import shutil

    _, d = saved
    broken = tmp_path / "b"
    shutil.copytree(d, broken)
    state = load_file(str(broken / "head.safetensors"))
    key = sorted(state)[0]
    state[key] = torch.zeros(*[s + 1 for s in state[key].shape])
    save_file(state, str(broken / "head.safetensors"))
    with pytest.raises(ModelError, match=rf"head\.safetensors: tensor {key} has shape"):
        load_models(broken)
    shutil.copy(d / "head.safetensors", broken / "head.safetensors")
    (broken / "x.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ModelError, match=r"x\.safetensors: unreadable"):
        load_models(broken)
    shutil.copy(d / "x.safetensors", broken / "x.safetensors")
    info = json.loads((broken / "model.json").read_text())
    info["format"] = 99
    (broken / "model.json").write_text(json.dumps(info))
    with pytest.raises(ModelError, match="format version 99 is not supported"):
        load_models(broken)


def test_single_set_files(saved, tmp_path):
    m, _ = saved
    sha = save_set(m, "night", tmp_path / "fog.safetensors", meta={"scene": "fog", "parent": "night", "metrics": {"map50": 0.5}})
    assert sha == file_sha256(tmp_path / "fog.safetensors")
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*"))
    fs, info = load_set(tmp_path / "fog.safetensors")
    assert info["meta"]["parent"] == "night" and info["meta"]["metrics"] == {"map50": 0.5}
    assert all(torch.equal(a, b) for a, b in zip(fs.state_dict().values(), m.bank["night"].state_dict().values()))
    target = _model()
    target.remove_set("night")
    name = add_set_file(target, tmp_path / "fog.safetensors", name="fog")
    assert name == "fog" and target.sets[-1] == "fog" and target.bank.meta["fog"]["scene"] == "fog"
    with pytest.raises(ModelError, match="already in the bank"):
        add_set_file(target, tmp_path / "fog.safetensors", name="fog")
    # a set of another width is refused before the bank changes
    wide = RGBXDetector.from_preset("tiny", ["a", "b", "c"], [], image_size=SIZE)
    wide.bank.channels = 48
    wide.add_set("wide")
    save_set(wide, "wide", tmp_path / "wide.safetensors")
    before = list(target.sets)
    with pytest.raises(ModelError, match="48 channels"):
        add_set_file(target, tmp_path / "wide.safetensors")
    assert target.sets == before
    with pytest.raises(ModelError, match="must end in .safetensors"):
        save_set(m, "day", tmp_path / "day.pt")
