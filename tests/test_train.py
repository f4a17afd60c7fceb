"""Training of the detector stack on a rendered synthetic set: a seeded tiny end-to-end base run,
the feature cache against full forward passes, resume, DDP with 2 CPU processes, batching and
targets, and the CLI (eval JSON, bad input)."""
from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from adapt.cli import app, main
from detector.cache import FeatureCache
from detector.checkpoint import load_models
from detector.config import TrainConfig, get_preset
from detector.data import effdet_targets, epoch_order, hflip, letterbox, prepare, prepare_samples
from detector.errors import ModelError
from detector.model import RGBXDetector
from detector.train_base import train_base
from detector.train_detector import train_detector
from detector.train_fusion import (cached_loss, evaluate_set_on_cache, full_forward_loss, train_fusion_set,
                                   train_fusion_set_full)
from scenarios.paired import PairedDataset
from scenarios.sample import Sample
from scenarios.world import render_dataset

SCENES = ["day", "night", "fog"]
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def _threads():
    old = torch.get_num_threads()
    torch.set_num_threads(1)  # robust when the 2 cores are shared (OpenMP spinning under load)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "data"
    render_dataset(root, SCENES, 40, size=128, seed=0, splits={"train": 0.6, "val": 0.2, "test": 0.2})
    return root


@pytest.fixture(scope="module")
def base(synth, tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "m"
    stages: list[tuple[str, str]] = []
    summary = train_base(PairedDataset(synth), out, preset="tiny", max_epochs=2, device="cpu",
                         stage=lambda n, w: stages.append((n, w)))
    return out, summary, stages


# ------------------------------------------------------------------------------ data


def test_letterbox_and_targets_follow_effdet_conventions():
    img = np.full((60, 120, 3), 255, np.uint8)
    canvas, scale = letterbox(img, 64, (0.5, 0.5, 0.5))
    assert scale == pytest.approx(64 / 120) and canvas.shape == (64, 64, 3)
    assert (canvas[:32] == 255).all() and (canvas[32:] == 128).all()  # padded bottom with the mean
    s = Sample("a", img, np.zeros((60, 120), np.uint8), boxes=np.array([[12, 6, 36, 30]], np.float32),
               labels=np.array([2]))
    ps = prepare_samples([s], 1, 64, ["person", "car", "bicycle"])
    np.testing.assert_allclose(ps.boxes[0], [[6.4, 3.2, 19.2, 16.0]], rtol=1e-5)
    np.testing.assert_allclose(ps.gt_original(0)[0], s.boxes, rtol=1e-5)
    t = effdet_targets([ps.boxes[0], np.zeros((0, 4))], [np.array([2]), np.zeros(0, np.int64)],
                       np.array([scale, 1.0]), np.array([[120, 60], [64, 64]]))
    np.testing.assert_allclose(t["bbox"][0, 0], [3.2, 6.4, 16.0, 19.2], rtol=1e-5)  # yxyx
    assert t["cls"].tolist() == [[3.0], [-1.0]]  # classes 1..N, -1 padding
    assert t["img_scale"][0] == pytest.approx(120 / 64)
    rgb, x, b = hflip(ps.rgb[0], ps.x[0], ps.boxes[0], 64)
    np.testing.assert_allclose(b, [[64 - 19.2, 3.2, 64 - 6.4, 16.0]], rtol=1e-5)
    assert (rgb[:, ::-1] == ps.rgb[0]).all()
    with pytest.raises(ModelError, match="outside"):
        prepare_samples([s], 1, 64, ["person"])


def test_epoch_order_is_seeded_and_ranks_are_disjoint():
    a, b = epoch_order(50, 8, 0, 3), epoch_order(50, 8, 0, 3)
    assert all((x == y).all() for x, y in zip(a, b))
    assert not all((x == y).all() for x, y in zip(a, epoch_order(50, 8, 0, 4)))
    r0, r1 = epoch_order(50, 8, 0, 3, rank=0, world=2), epoch_order(50, 8, 0, 3, rank=1, world=2)
    assert len(r0) == len(r1) == 3
    assert not set(np.concatenate(r0)) & set(np.concatenate(r1))


# ------------------------------------------------------------------------------ end to end


def test_base_run_trains_every_stage_and_loss_decreases(base):
    out, summary, stages = base
    st = summary["stages"]
    assert set(st) == {"rgb", "x", "set:agnostic", "set:x-adapter", "set:day", "set:night", "set:fog", "classifier"}
    for modality in ("rgb", "x"):
        h = st[modality]["history"]
        assert len(h) == 2 and h[-1]["loss"] < 0.95 * h[0]["loss"], h  # 2 epochs on 72 stills: drops of 8 % and more seen
    h = st["set:agnostic"]["history"]
    assert h[-1]["loss"] < h[0]["loss"]
    assert st["classifier"]["val_top1"] >= 0.6  # day / night / fog differ grossly in brightness
    assert [w for _, w in stages] and all(w in ("start", "done") for _, w in stages)
    assert json.loads((out / "train_base.json").read_text())["settings"]["scenes"] == sorted(SCENES)  # reader order: by file name


def test_model_directory_loads_strictly_and_matches_training(base, synth):
    out, summary, _ = base
    model = load_models(out)
    assert set(model.sets) == {"agnostic", "x-adapter", "day", "night", "fog"}
    assert model.scenes == sorted(SCENES) and model.bank["x-adapter"].zero_rgb and not model.bank["agnostic"].zero_rgb
    ds = PairedDataset(synth)
    val = FeatureCache.build(model, prepare(ds, ds.indices(set(SCENES), "val"), model.image_size))
    # the saved agnostic set reproduces its best validation score
    assert evaluate_set_on_cache(model, "agnostic", val) == pytest.approx(summary["stages"]["set:agnostic"]["best_map50"], abs=1e-6)
    # a tensor of the wrong shape is refused with one line naming the file
    from safetensors.torch import load_file, save_file

    bad = out.parent / "bad"
    shutil.copytree(out, bad, ignore=shutil.ignore_patterns("stages"))
    state = load_file(str(out / "x.safetensors"))
    key = next(k for k in state if k.startswith("class_net"))
    state[key] = torch.zeros(3)
    save_file(state, str(bad / "x.safetensors"))
    with pytest.raises(ModelError, match="x.safetensors"):
        load_models(bad)


def test_rerun_resumes_from_cached_stages(base, synth):
    out, summary, _ = base
    before = (out / "sets" / "night.safetensors").read_bytes()
    stages = []
    again = train_base(PairedDataset(synth), out, preset="tiny", max_epochs=2, device="cpu",
                       stage=lambda n, w: stages.append(w))
    assert stages and set(stages) == {"cached"}
    assert again["stages"]["rgb"]["history"] == summary["stages"]["rgb"]["history"]
    assert (out / "sets" / "night.safetensors").read_bytes() == before
    with pytest.raises(ModelError, match="other settings"):
        train_base(PairedDataset(synth), out, preset="tiny", max_epochs=3, device="cpu")


def test_a_cached_classifier_of_another_frame_vector_is_retrained(base, synth, tmp_path):
    """A stage folder from before the frame vector grew (e.g. image statistics added): the
    classifier stage is retrained instead of failing to load, and every other stage is reused."""
    from safetensors.torch import load_file, save_file

    out = Path(shutil.copytree(base[0], tmp_path / "m"))
    weights = out / "stages" / "classifier.safetensors"
    state = load_file(str(weights))
    state["linear.weight"] = state["linear.weight"][:, :-3].contiguous()  # an older, narrower vector
    save_file(state, str(weights))
    stages: list[tuple[str, str]] = []
    train_base(PairedDataset(synth), out, preset="tiny", max_epochs=2, device="cpu",
               stage=lambda n, w: stages.append((n, w)))
    notes = dict(stages)
    assert notes["classifier"] == "done" and ("classifier", "stale (other frame vector), retraining") in stages
    assert {w for n, w in stages if n.startswith("set ")} == {"cached"}
    model = load_models(out)
    assert model.classifier.linear.weight.shape[1] == model.pooled_dim


def test_excluded_scene_is_absent_from_everything(synth, tmp_path):
    out = tmp_path / "loso"
    summary = train_base(PairedDataset(synth), out, preset="tiny", exclude_scene="fog", max_epochs=1, device="cpu")
    model = load_models(out)
    assert model.scenes == ["day", "night"] and "fog" not in model.sets
    assert set(model.sets) == {"agnostic", "x-adapter", "day", "night"}
    assert summary["settings"]["train_images"] == 48 and summary["settings"]["val_images"] == 16


# ------------------------------------------------------------------------------ cache


def test_cached_fusion_training_matches_full_forward(base, synth):
    out, _, _ = base
    model = load_models(out)
    ds = PairedDataset(synth)
    ps = prepare(ds, ds.indices(set(SCENES), "train")[:24], model.image_size)
    cache = FeatureCache.build(model, ps, batch_size=5)
    idx = [0, 3, 7, 11, 20]
    for name in ("agnostic", "night"):
        a = cached_loss(model, name, cache, idx).item()
        b = full_forward_loss(model, name, ps, idx).item()
        assert a == pytest.approx(b, rel=5e-3), name  # fp16 features, fp32 labels
    assert cached_loss(model, "agnostic", cache, idx).item() != pytest.approx(
        cached_loss(model, "x-adapter", cache, idx).item(), rel=1e-4)
    # the x-adapter control never sees RGB: scrambling the cached RGB maps changes nothing for it
    scrambled = FeatureCache.from_arrays([cache.arrays(i) for i in range(len(cache))])
    for l in range(model.num_levels):
        scrambled.data[f"rgb_{l}"] = np.random.default_rng(l).normal(size=scrambled.data[f"rgb_{l}"].shape).astype(np.float16)
    assert cached_loss(model, "x-adapter", scrambled, idx).item() == cached_loss(model, "x-adapter", cache, idx).item()
    assert cached_loss(model, "agnostic", scrambled, idx).item() != cached_loss(model, "agnostic", cache, idx).item()
    # items round-trip through plain arrays (the agent's store) and through npy files
    again = FeatureCache.from_arrays([cache.arrays(i) for i in range(len(cache))])
    assert cached_loss(model, "agnostic", again, idx).item() == cached_loss(model, "agnostic", cache, idx).item()
    assert again.scenes == cache.scenes and again.gt(3)[0].tolist() == cache.gt(3)[0].tolist()
    disk = FeatureCache.load(cache.save(out.parent / "cache"))
    assert cached_loss(model, "agnostic", disk, idx).item() == cached_loss(model, "agnostic", cache, idx).item()
    assert cache.arrays(0)["rgb_0"].dtype == np.float16
    # one epoch of training from the cache and from full forward passes: same losses
    cfg = TrainConfig(batch_size=8, lr=1e-3, max_epochs=2, patience=10, warmup_steps=0, seed=0)
    m1 = train_fusion_set(model, "c1", cache, cache, init_from="agnostic", cfg=cfg)
    m2 = train_fusion_set_full(model, "c2", ps, cache, init_from="agnostic", cfg=cfg)
    l1 = [h["loss"] for h in m1["history"]]
    l2 = [h["loss"] for h in m2["history"]]
    np.testing.assert_allclose(l1, l2, rtol=1e-2)


def test_fresh_set_does_not_depend_on_what_ran_before(base, synth):
    """A resumed base run and an uninterrupted one must train the same sets: a fresh set's init
    comes from the run's seed and its name, not from the global generator's state."""
    out, _, _ = base
    ds = PairedDataset(synth)
    cfg = TrainConfig(batch_size=8, lr=1e-3, max_epochs=1, patience=10, warmup_steps=0, seed=0)
    model = load_models(out)
    cache = FeatureCache.build(model, prepare(ds, ds.indices(set(SCENES), "train")[:16], model.image_size))
    states = []
    for burn in (0, 1000):
        model = load_models(out)
        torch.manual_seed(123)
        torch.rand(burn)  # whatever ran earlier in the process
        train_fusion_set(model, "fresh", cache, cache, init_from=None, cfg=cfg)
        states.append({k: v.clone() for k, v in model.bank["fresh"].state_dict().items()})
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_l2_to_init_pulls_a_grown_set_toward_its_start(base, synth):
    """A set grown from the fallback with a strong pull toward it ends nearer its start than the
    same training without the pull (same seed, same cache)."""
    out, _, _ = base
    ds = PairedDataset(synth)
    cfg = TrainConfig(batch_size=8, lr=1e-2, max_epochs=2, patience=10, warmup_steps=0, seed=0)
    dist = {}
    for l2 in (0.0, 100.0):
        model = load_models(out)
        cache = FeatureCache.build(model, prepare(ds, ds.indices(split="train")[:16], model.image_size))
        start = {k: v.clone() for k, v in model.bank["agnostic"].state_dict().items()}
        r = train_fusion_set(model, "grown", cache, cache, init_from="agnostic", cfg=cfg, l2_to_init=l2)
        assert r["l2_to_init"] == l2
        now = model.bank["grown"].state_dict()
        dist[l2] = sum(float(((now[k].float() - start[k].float()) ** 2).sum()) for k in start)
    assert dist[0.0] > 0
    assert dist[100.0] < 0.5 * dist[0.0], dist


# ------------------------------------------------------------------------------ resume, DDP


def test_detector_resume_continues_from_saved_epoch(synth, tmp_path):
    ds = PairedDataset(synth)
    p = get_preset("tiny")
    tr = prepare(ds, ds.indices(split="train")[:24], p.branch.image_size)
    va = prepare(ds, ds.indices(split="val")[:8], p.branch.image_size)
    cfg = TrainConfig(batch_size=8, max_epochs=3, patience=10, warmup_steps=2, seed=1)

    def fresh():
        torch.manual_seed(0)
        return RGBXDetector.from_preset("tiny", ds.class_names, scenes=SCENES)

    whole = train_detector(fresh(), "x", tr, va, cfg, out_dir=tmp_path / "a", device="cpu")

    class Stop(Exception):
        pass

    def stop_after_two(done, total, info):
        if done == 2:
            raise Stop

    with pytest.raises(Stop):
        train_detector(fresh(), "x", tr, va, cfg, out_dir=tmp_path / "b", device="cpu", progress=stop_after_two)
    seen = []
    resumed = train_detector(fresh(), "x", tr, va, cfg, out_dir=tmp_path / "b", device="cpu",
                             progress=lambda d, t, i: seen.append(d))
    assert seen == [3]  # only the third epoch ran again
    assert [h["epoch"] for h in resumed["history"]] == [0, 1, 2]
    np.testing.assert_allclose([h["loss"] for h in resumed["history"]], [h["loss"] for h in whole["history"]],
                               rtol=1e-5)
    from safetensors import safe_open

    ckpt = tmp_path / "b" / "x_detector.ckpt"
    with safe_open(str(ckpt), framework="pt") as f:  # arrays and a JSON header: nothing to unpickle
        assert "rgbx_fit" in f.metadata()
    ckpt.write_bytes(pickle.dumps({"version": 2}))
    with pytest.raises(ModelError, match="not a 'x detector' training checkpoint"):
        train_detector(fresh(), "x", tr, va, cfg, out_dir=tmp_path / "b", device="cpu")


@pytest.mark.slow
def test_ddp_two_cpu_processes(synth, tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "adapt", "train", "detector", "--data", str(synth), "--out", str(out), "--modality", "x",
           "--max-epochs", "1", "--json"]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    metrics = json.loads(r.stdout.strip().splitlines()[-1])
    assert metrics["world_size"] == 2 and metrics["epochs"] == 1
    # each rank took half of the batches: 72 train images, batch 8 -> 9 batches -> 4 per rank
    assert (out / "x.safetensors").is_file() and (out / "x_detector.ckpt").is_file()
    model = RGBXDetector.from_preset("tiny", ["person", "car", "bicycle"])
    from safetensors.torch import load_file

    model.x.load_state_dict(load_file(str(out / "x.safetensors")), strict=True)


# ------------------------------------------------------------------------------ CLI


def test_eval_json_has_the_keys_and_writes_detections(base, synth, tmp_path):
    out, _, _ = base
    det = tmp_path / "dets.json"
    r = CliRunner().invoke(app, ["eval", "--models", str(out), "--data", str(synth), "--json", "--n-boot", "20",
                                 "--detections", str(det), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    for mode in ("rgb", "x", "agnostic", "adaptive", "x-adapter"):
        assert set(res["map50"][mode]) == set(SCENES) | {"all"}
        assert all(v is None or 0.0 <= v <= 1.0 for v in res["map50"][mode].values())
        assert set(res["ci95_map50"][mode]) == set(SCENES) | {"all"}
    assert set(res["classifier_top1"]) == set(SCENES) | {"all"}
    assert res["images"]["all"] == 24
    test_ids = {PairedDataset(synth).infos[i].image_id for i in PairedDataset(synth).indices(split="test")}
    rows = json.loads(det.read_text())
    assert rows and {r["image_id"] for r in rows} <= test_ids
    assert sum(res["routing"]["adaptive"][s].get(s, 0) for s in SCENES) + \
        sum(res["routing"]["adaptive"][s].get("agnostic", 0) for s in SCENES) == 24


def test_train_base_bad_scene_is_one_line_and_writes_nothing(synth, tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as e:
        main(["train", "base", "--data", str(synth), "--out", str(out), "--exclude-scene", "mars"])
    assert e.value.code == 2
    msg = capsys.readouterr().err.strip().splitlines()
    assert len(msg) == 1 and "mars" in msg[0] and msg[0].startswith("rgbx: error:")
    assert not out.exists()


def test_bench_json_on_models_and_on_an_untrained_preset(base, synth):
    """Both ways of `rgbx bench` print every ratio (a benchmark: nothing about speed is asserted)."""
    out, _, _ = base
    small = ["--frames", "4", "--repeats", "1", "--train-items", "8", "--threads", "1", "--device", "cpu", "--json"]
    for how in (["--models", str(out)], ["--preset", "tiny", "--image-size", "256", "--backbone", "native"]):
        r = CliRunner().invoke(app, ["bench", "--data", str(synth), *how, *small])
        assert r.exit_code == 0, r.output
        res = json.loads(r.stdout)
        assert set(res["batch1"]["ratios"]) >= {"adaptive_over_agnostic", "agnostic_over_rgb", "sequential_bound"}
        assert res["fusion_epoch"]["speedup"] > 0 and res["fusion_epoch"]["items"] == 8
    assert res["image_size"] == 256


def test_timed_functions_take_turns_item_by_item_starting_one_later_each_item():
    from detector.bench import timed_many

    calls = []
    fns = {name: (lambda k, name=name: calls.append((name, k))) for name in "abc"}
    out = timed_many(fns, 4, torch.device("cpu"), repeats=2, warmup=0)
    assert set(out) == {"a", "b", "c"} and all(v >= 0 for v in out.values())
    first = calls[:12]  # one repeat: every item runs all three before the next item
    assert [k for _, k in first] == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    starts = [calls[3 * k][0] for k in range(8)]  # both repeats: the start moves on item by item
    assert starts == ["b", "c", "a", "b", "c", "a", "b", "c"]


@pytest.mark.parametrize("args", [[], ["--models", "m", "--preset", "tiny"], ["--preset", "tiny", "--image-size", "200"]])
def test_bench_bad_options_are_one_line(synth, args, capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", "--data", str(synth), *args])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().startswith("rgbx: error:")


def test_train_fusion_and_classifier_commands_update_the_models_dir(base, synth, tmp_path):
    out, _, _ = base
    m = Path(shutil.copytree(out, tmp_path / "m"))
    r = CliRunner().invoke(app, ["train", "fusion", "--models", str(m), "--data", str(synth), "--name", "dusk-like",
                                 "--scene", "night", "--init-from", "agnostic", "--max-epochs", "1", "--device", "cpu",
                                 "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["epochs"] == 1
    assert "dusk-like" in load_models(m).sets
    r = CliRunner().invoke(app, ["train", "classifier", "--models", str(m), "--data", str(synth), "--device", "cpu",
                                 "--json"])
    assert r.exit_code == 0, r.output
