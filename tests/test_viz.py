"""rgbx viz and adapt.study.viz: attention profiles (shape, normalisation, share), the attention plot
(paper colours), detections drawn on RGB | X, the detection grid, and the CLI's exit codes.

An untrained tiny model (64 px) and 4 rendered stills per scene keep this fast; the numbers
checked are properties of the drawing/normalisation code, not of a trained detector."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from detector.errors import ModelError

torch.set_num_threads(1)

SIZE = 64
CLASSES = ["person", "car", "bicycle"]
SETS = ("agnostic", "day", "night")  # fog has no set of its own
CRIMSON = (220, 20, 60)  # RGB


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from detector.checkpoint import save_models
    from detector.model import RGBXDetector
    from scenarios.paired import PairedDataset
    from scenarios.world import render_dataset

    root = tmp_path_factory.mktemp("viz")
    data = render_dataset(root / "data", ["day", "night", "fog"], 4, size=SIZE, seed=1,
                          splits={"train": 0.5, "test": 0.5}, classes=CLASSES)
    torch.manual_seed(0)
    model = RGBXDetector.from_preset("tiny", CLASSES, scenes=["day", "night"], image_size=SIZE)
    for name in SETS:
        model.add_set(name)
    models = save_models(model, root / "models")
    return {"root": root, "data": data, "models": models, "model": model, "ds": PairedDataset(data)}


def _png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} is not a readable image"
    return img[..., ::-1]  # RGB


def _has_colour(img: np.ndarray, rgb, tol: int = 12) -> int:
    return int((np.abs(img.astype(int) - np.asarray(rgb)).max(axis=-1) <= tol).sum())


# ---------------------------------------------------------------------------------- attention
def test_attention_profile_normalised_and_share_invariant(world):
    from adapt.study.viz import attention_profile, attention_share, attention_weights
    from detector.data import prepare

    model, ds = world["model"], world["ds"]
    night = ds.indices({"night"}, "test")
    raw = attention_weights(model, ds, night, "night")
    assert raw.shape == (model.num_levels, 2 * model.channels) and (raw > 0).all() and (raw < 1).all()
    prof = attention_profile(model, ds, night, "night")
    assert prof.shape == (2 * model.channels,)
    assert prof.min() > 0 and prof.max() == pytest.approx(1.0)  # divided by the max
    assert np.allclose(prof, raw.mean(0) / raw.mean(0).max())
    # division keeps ratios: the X share is the same raw or normalised, and lies strictly in (0, 1)
    assert attention_share(prof) == pytest.approx(attention_share(raw))
    assert 0.0 < attention_share(prof) < 1.0
    # a PreparedSet gives the same profile as the dataset it was made from
    ps = prepare(ds, night, model.image_size)
    assert np.allclose(attention_profile(model, ps, None, "night"), prof, atol=1e-6)
    # another set gives other weights on the same frames
    assert not np.allclose(attention_profile(model, ps, None, "day"), prof)
    with pytest.raises(ModelError):
        attention_profile(model, ps, None, "fog")


def test_attention_share_sees_a_set_leaning_on_x(world):
    """A set whose channel MLP favours X channels (bias +1 on X, -1 on RGB logits) reads as
    X-heavy through the whole pipeline: the check the demo's night/fog-vs-day claim relies on."""
    from adapt.study.viz import attention_profile, attention_share

    model, ds = world["model"], world["ds"]
    idx = ds.indices({"night"}, "test")
    fs = model.add_set("lean-x", init_from="night")
    try:
        c = model.channels
        with torch.no_grad():
            for block in fs:
                block.mlp[2].bias[:c] -= 1.0
                block.mlp[2].bias[c:] += 1.0
        base, lean = (attention_share(attention_profile(model, ds, idx, n)) for n in ("night", "lean-x"))
        assert lean > base + 0.2 and lean > 0.7
    finally:
        model.remove_set("lean-x")


def test_attention_share_values():
    from adapt.study.viz import attention_share

    assert attention_share(np.r_[np.ones(4), 3 * np.ones(4)]) == pytest.approx(0.75)
    assert attention_share(np.r_[2 * np.ones(4), 2 * np.ones(4)]) == pytest.approx(0.5)
    assert attention_share(np.r_[np.ones(4), np.zeros(4)]) == pytest.approx(0.0)


def test_plot_attention_paper_colours(tmp_path):
    from adapt.study.viz import plot_attention

    c = 16
    rgb_heavy = np.r_[np.ones(c), 0.2 * np.ones(c)]
    x_heavy = rgb_heavy[::-1].copy()
    path = plot_attention({"day": rgb_heavy, "night": x_heavy, "fog: no set": None}, tmp_path / "a.png", ncols=2)
    img = _png(path)
    assert img.shape[0] > 200 and img.shape[1] > 600 and img.std() > 20
    assert _has_colour(img, CRIMSON) > 500 and _has_colour(img, (0, 0, 0), tol=5) > 500
    assert not list(tmp_path.glob(".*tmp"))
    with pytest.raises(ModelError):
        plot_attention({"empty": None}, tmp_path / "b.png")
    assert not (tmp_path / "b.png").exists()


# --------------------------------------------------------------------------------- detections
def test_draw_detections_boxes_on_both_halves():
    from adapt.study.viz import GT_COLOUR, class_colours, draw_detections
    from detector.model import Detections

    rgb = np.full((64, 64, 3), 90, np.uint8)
    x = np.full((64, 64), 90, np.uint8)
    det = Detections(np.array([[10, 10, 40, 40], [5, 45, 20, 60]], np.float32),
                     np.array([0.9, 0.1], np.float32), np.array([1, 0], np.int64))
    gt = (np.array([[44, 4, 60, 20]], np.float32), np.array([2]))
    img = draw_detections((rgb, x, *gt), det, CLASSES, score_threshold=0.3, side=128)
    assert img.shape == (128, 2 * 128 + 2, 3)
    car, person = class_colours(3)[1], class_colours(3)[0]
    left, right = img[:, :128], img[:, 130:]
    for half in (left, right):
        assert _has_colour(half[70:90], car, tol=2) > 0  # left edge of the car box at x = 20 (scaled 2x)
        assert tuple(half[60, 20]) == car
        assert _has_colour(half, person, tol=30) == 0  # score 0.1 < 0.3: not drawn
        assert tuple(half[8, 100]) == GT_COLOUR  # ground truth box: top edge at y = 4 (scaled 2x)
    bare = draw_detections((rgb, x), None, CLASSES, side=128)
    assert _has_colour(bare, car, tol=2) == 0
    with pytest.raises(ModelError):
        draw_detections((rgb, x[:32]), None, CLASSES)


def test_detection_grid_png(world, tmp_path):
    from adapt.study.viz import detection_grid

    ds = world["ds"]
    idx = ds.indices({"day"}, "test")[:1] + ds.indices({"fog"}, "test")[:1]
    path = detection_grid(world["model"], ds, idx, ["rgb", "adaptive", "fixed:night"], tmp_path / "g.png",
                          tile_side=96)
    img = _png(path)
    # 3 cells of RGB | X (96 + 2 + 96 px) with 6 px gaps; 2 rows of 16 + 96 + 4 px under a 22 px legend
    assert img.shape == (22 + 2 * (16 + 96 + 4), 3 * 194 + 2 * 6, 3)
    assert img.std() > 20
    with pytest.raises(ModelError, match="unknown mode"):
        detection_grid(world["model"], ds, idx, ["rgb", "fusion"], tmp_path / "h.png")
    with pytest.raises(ModelError, match="lacks"):
        detection_grid(world["model"], ds, idx, ["x-adapter"], tmp_path / "h.png")
    assert not (tmp_path / "h.png").exists()


# ---------------------------------------------------------------------------------------- CLI
def _main(argv):
    from adapt.cli import main

    try:
        main(argv)
    except SystemExit as e:
        return e.code
    return 0


def test_cli_viz_writes_both_pngs(world, tmp_path, capsys):
    out = tmp_path / "viz"
    code = _main(["viz", "--models", str(world["models"]), "--data", str(world["data"]), "--out", str(out),
                  "--frames", "3", "--modes", "rgb,x,agnostic,adaptive", "--device", "cpu", "--threads", "1"])
    text = capsys.readouterr().out
    assert code == 0
    for name in ("detections.png", "attention.png", "attention.json"):
        assert f"wrote {out / name}" in text
    det, att = _png(out / "detections.png"), _png(out / "attention.png")
    assert det.shape[0] > 3 * 96 and det.shape[1] > 4 * 2 * 192 and det.std() > 20
    assert _has_colour(att, CRIMSON) > 500
    import json

    js = json.loads((out / "attention.json").read_text())
    assert set(js["x_share"]) == {"day", "night", "fog"}
    assert set(js["x_share"]["day"]) == {"day", "agnostic"} and set(js["x_share"]["fog"]) == {"agnostic"}
    assert all(0 < v < 1 for d in js["x_share"].values() for v in d.values())
    assert f"set night {js['x_share']['night']['night']:.3f}" in text


@pytest.mark.parametrize("change, message", [
    ({"--models": "missing"}, "not found"),
    ({"--modes": "rgb,bogus"}, "unknown mode 'bogus'"),
    ({"--modes": "x-adapter"}, "lacks"),
    ({"--scenes": "day,snow"}, "unknown scene 'snow'"),
])
def test_cli_viz_bad_input(world, tmp_path, capsys, change, message):
    out = tmp_path / "viz"
    args = {"--models": str(world["models"]), "--data": str(world["data"]), "--out": str(out), "--device": "cpu"}
    args.update({k: (str(tmp_path / v) if k == "--models" else v) for k, v in change.items()})
    code = _main(["viz", *[t for kv in args.items() for t in kv]])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("rgbx: error:") and message in err[0]
    assert not out.exists()
