"""A set that carries its own X normalisation: frames routed to it get X maps computed with it,
other frames and the X branch itself are untouched, files round-trip strictly, and a job with
``module="xnorm"`` trains one, gates it on its own X maps and registers it."""
from __future__ import annotations

import copy
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from adapt.agent.runtime import JOB_KIND
from adapt.config import JobConfig
from adapt.agent.worker import work
from detector.checkpoint import add_set_file, load_set, save_set
from detector.config import TrainConfig
from detector.data import make_batch, prepare_samples
from detector.errors import ModelError
from detector.model import RGBXDetector
from detector.train_detector import adabn_pairs, train_x_norm
from memory.store import Store
from scenarios.sample import Sample

SIZE = 64


def requeue_with(agent_dir: Path, **job) -> int:
    """The agent's pending job replaced by one on the same candidate with other JobConfig fields."""
    with Store.open(agent_dir, create=False) as st:
        old = st.jobs.claim("test", kinds=[JOB_KIND])
        st.jobs.fail(old.id, "replaced by a test", owner="test")
        return st.jobs.enqueue(JOB_KIND, old.candidate_id, {**old.params, "job": asdict(JobConfig(**{**old.params["job"], **job}))})


@pytest.fixture(scope="module")
def model() -> RGBXDetector:
    torch.manual_seed(0)
    m = RGBXDetector.from_preset("tiny", ["person", "car"], image_size=SIZE)
    m.add_set("agnostic")
    m.eval()
    return m


def shifted(m: RGBXDetector, scale: float = 1.5):
    return [(w * scale, b + 0.1) for w, b in m.x_norm_pairs()]


def test_routed_frames_get_the_sets_x_maps_and_nothing_else_moves(model):
    t = torch.rand(4, 3, SIZE, SIZE)
    before = [p.clone() for p in model.x.parameters()]
    base = model.x_maps(t)
    model.put_set("own", model.bank["agnostic"].with_xnorm(model.x_norm_pairs()), replace=True)
    model.put_set("moved", model.bank["agnostic"].with_xnorm(shifted(model)), replace=True)
    same = model.x_maps(t, ["own"] * 4)  # its normalisation is the branch's own: identical maps
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(base, same))
    mixed = model.x_maps(t, ["agnostic", "moved", None, "moved"])
    alone = model.x_maps(t[[1, 3]], ["moved", "moved"])
    for level in range(len(base)):
        assert torch.allclose(mixed[level][[0, 2]], base[level][[0, 2]], atol=1e-6)
        assert torch.allclose(mixed[level][[1, 3]], alone[level], atol=1e-5)
        assert not torch.allclose(mixed[level][[1, 3]], base[level][[1, 3]], atol=1e-3)
    assert all(torch.equal(a, b) for a, b in zip(before, model.x.parameters()))  # restored after each group


def test_a_cache_given_a_sets_x_maps_equals_one_built_with_them(model):
    """with_x_set recomputes the X maps only; what it shares (RGB maps, pooled, anchor labels)
    does not depend on the X branch, so it equals a cache built for the set from scratch."""
    import numpy as np

    from detector.cache import FeatureCache
    from detector.data import prepare_samples
    from scenarios.sample import Sample

    rng = np.random.default_rng(0)
    samples = [Sample(f"s{i}", rng.integers(0, 255, (SIZE, SIZE, 3), np.uint8), rng.integers(0, 255, (SIZE, SIZE), np.uint8),
                      np.array([[4.0, 6.0, 30.0, 40.0]], np.float32), np.array([i % 2]), scene="day", image_id=i + 1)
               for i in range(5)]
    ps = prepare_samples(samples, 5, SIZE, model.class_names)
    model.put_set("moved", model.bank["agnostic"].with_xnorm(shifted(model)), replace=True)
    base = FeatureCache.build(model, ps, batch_size=2)
    built = FeatureCache.build(model, ps, batch_size=2, x_set="moved")
    shared = base.with_x_set(model, ps, "moved", batch_size=3)
    assert set(shared.data) == set(built.data)
    for k in built.data:
        assert np.allclose(np.asarray(shared.data[k], np.float32), np.asarray(built.data[k], np.float32),
                           rtol=4e-3, atol=1e-2), k  # fp16 storage: a batch of another size may round one ULP apart
    assert not np.allclose(np.asarray(shared.data["x_0"], np.float32), np.asarray(base.data["x_0"], np.float32), atol=1e-2)
    with pytest.raises(ModelError, match="not this cache's frames"):
        base.with_x_set(model, prepare_samples(samples[::-1], 5, SIZE, model.class_names), "moved")


def test_a_set_with_head_normalisation_decodes_its_own_frames_with_it_and_trains_through_it(model, tmp_path):
    head = [(b.weight.detach() * 1.5, b.bias.detach() + 0.1) for b in model.head_norm_layers()]
    model.put_set("headed", model.bank["agnostic"].with_xnorm(model.x_norm_pairs(), head), replace=True)
    t = model.inputs(torch.rand(3, 3, SIZE, SIZE), torch.rand(3, 1, SIZE, SIZE))[1]
    with torch.no_grad():
        fused = model.bifpn("x", model.backbone("x", t))  # maps of the shapes the head decodes
    names = ["headed", "agnostic", "headed"]
    with torch.no_grad():
        got = model.head_outputs(fused, names)
        plain = model.head_outputs(fused)
        with model._head_norm_of("headed"):
            swapped = model.head(fused)
    for level in range(len(fused)):
        assert torch.allclose(got[0][level][[0, 2]], swapped[0][level][[0, 2]], atol=1e-5)
        assert torch.allclose(got[0][level][1], plain[0][level][1], atol=1e-5)  # batches of 1 and 3: kernels may differ
    assert not torch.allclose(got[0][0][0], plain[0][0][0])
    # a set trains through it: its gradient flows and the head's own values never move
    before = [b.weight.clone() for b in model.head_norm_layers()]
    model.set_trainable("fusion:headed")
    feats = [f.requires_grad_(True) for f in fused]
    model.head_outputs(feats, ["headed"] * 3)[0][0].sum().backward()
    model.set_trainable("none")
    assert feats[0].grad is not None and float(feats[0].grad.abs().sum()) > 0
    assert all(torch.equal(a, b.weight) for a, b in zip(before, model.head_norm_layers()))
    path = tmp_path / "headed.safetensors"
    save_set(model, "headed", path)
    info = json.loads(path.with_suffix(".json").read_text())
    assert info["headnorm_channels"] == [b.num_features for b in model.head_norm_layers()]
    fs, _ = load_set(path)
    assert fs.has_headnorm and all(torch.equal(a, w) for (a, _), (w, _) in zip(fs.headnorm(), head))
    info["headnorm_channels"] = [True]
    path.with_suffix(".json").write_text(json.dumps(info))
    with pytest.raises(ModelError, match="headnorm_channels"):
        load_set(path)
    model.remove_set("headed")


def test_a_set_with_x_normalisation_round_trips_strictly(model, tmp_path):
    model.put_set("moved", model.bank["agnostic"].with_xnorm(shifted(model)), replace=True)
    path = tmp_path / "moved.safetensors"
    save_set(model, "moved", path)
    info = json.loads(path.with_suffix(".json").read_text())
    assert info["xnorm_channels"] == [b.num_features for b in model.x_norm_layers()]
    fs, _ = load_set(path)
    assert fs.has_xnorm and fs.xnorm_values() == 2 * sum(info["xnorm_channels"])
    for (w, b), (w0, b0) in zip(fs.xnorm(), model.bank["moved"].xnorm()):
        assert torch.equal(w, w0) and torch.equal(b, b0)
    info["xnorm_channels"] = info["xnorm_channels"][:-1]  # a JSON that does not describe the file
    path.with_suffix(".json").write_text(json.dumps(info))
    with pytest.raises(ModelError, match="xnorm_b"):
        add_set_file(model, path, name="broken")
    assert "broken" not in model.sets


def test_a_job_can_train_an_x_normalisation(agent_copy):
    jid = requeue_with(agent_copy, module="xnorm", epochs=1, init_from="fallback")
    status = work(agent_copy, once=True, device="cpu")[0]
    assert status["id"] == jid and status["status"] in ("done", "rejected"), status
    d = agent_copy / "jobs" / str(jid)
    train = json.loads((d / "train.json").read_text())
    assert train["module"] == "xnorm" and train["module_values"] > 0
    assert set(train["module_val_map50"]) >= {"agnostic", "trained"}
    assert train["module_kept"] in train["module_val_map50"]
    fs, info = load_set(d / "set.safetensors")
    assert fs.has_xnorm and info["meta"]["module"] == "xnorm"
    gate = json.loads((d / "gate.json").read_text())
    assert 0.0 <= gate["map50_new"] <= 1.0
    with Store.open(agent_copy, create=False) as st:
        if status["status"] == "done":
            (entry,) = st.bank.active()
            assert load_set(st.root / entry.path)[0].has_xnorm


def test_the_x_normalisation_fit_trains_what_a_set_carries_and_nothing_else(model):
    ps = prepare_samples([Sample("a", np.zeros((SIZE, SIZE, 3), np.uint8), np.zeros((SIZE, SIZE), np.uint8),
                                 np.asarray([[8, 8, 40, 40]], np.float32), np.asarray([1]))], 1, SIZE, model.class_names)
    cfg = TrainConfig(max_epochs=1, patience=1, warmup_steps=1, batch_size=1)
    pairs, head, m = train_x_norm(model, ps, ps, cfg)
    assert model.head_is_x  # the tiny preset's fused head is a copy of the X head: its part is fitted too
    assert m["parameters"] == sum(2 * b.num_features for b in model.x_norm_layers() + model.x_head_norm_layers())
    assert [w.shape for w, _ in pairs] == [w.shape for w, _ in model.x_norm_pairs()]
    assert [w.shape for w, _ in head] == [b.weight.shape for b in model.head_norm_layers()]


def test_the_x_only_candidate_scores_the_normalised_x_detector_alone(agent_copy):
    # a fresh x-passthrough set in front of the fused head (a copy of the X head) carrying the
    # fitted X and head normalisation decodes what the fitted X detector decodes: the same mAP
    jid = requeue_with(agent_copy, module="xnorm", epochs=2, init_from="fallback", xnorm_x_only=True)
    status = work(agent_copy, once=True, device="cpu")[0]
    assert status["id"] == jid and status["status"] in ("done", "rejected"), status
    train = json.loads((agent_copy / "jobs" / str(jid) / "train.json").read_text())
    scores = train["module_val_map50"]
    assert set(scores) >= {"agnostic", "x-passthrough", "trained"}
    assert scores["x-passthrough"] == pytest.approx(train["xnorm_fit"]["best_map50"], abs=1e-3)
    assert train["module_kept"] in scores


def test_an_accepted_module_is_refit_on_every_buffered_frame_and_that_is_banked(agent_copy):
    # a gate that accepts whatever trained (margin -1, no classifier limit): the test is of the refit
    jid = requeue_with(agent_copy, module="xnorm", epochs=1, init_from="fallback", refit=True, gate_level=None,
                       gate_margin=-1.0, gate_max_cls_drop=1.0, adopt_unknown_set=False)
    status = work(agent_copy, once=True, device="cpu")[0]
    assert status["id"] == jid and status["status"] == "done", status
    d = agent_copy / "jobs" / str(jid)
    refit = json.loads((d / "refit.json").read_text())
    rows = json.loads((d / "labels.json").read_text())["rows"]
    train = json.loads((d / "train.json").read_text())
    assert refit["frames"] == len(rows) > train["train_frames"] and refit["xnorm_epochs"] >= 1
    gated, _ = load_set(d / "set.safetensors")
    again, info = load_set(d / "refit_set.safetensors")
    assert info["meta"]["refit"] and again.has_xnorm
    assert any(not torch.equal(w0, w1) for (w0, _), (w1, _) in zip(gated.xnorm(), again.xnorm()))
    with Store.open(agent_copy, create=False) as st:
        (entry,) = [e for e in st.bank.active() if e.job_id == jid]
        assert entry.metrics["refit"] is True
        banked, _ = load_set(st.root / entry.path)
    assert all(torch.equal(w0, w1) and torch.equal(b0, b1) for (w0, b0), (w1, b1) in zip(banked.xnorm(), again.xnorm()))


def test_the_refit_can_take_its_epochs_from_a_fit_chosen_on_the_gates_tail(agent_copy):
    # with an AdaBN start (xnorm_prior): every one of the job's three X-normalisation fits takes it
    jid = requeue_with(agent_copy, module="xnorm", epochs=2, init_from="fallback", refit=True, refit_epochs="tail",
                       gate_level=None, gate_margin=-1.0, gate_max_cls_drop=1.0, adopt_unknown_set=False,
                       xnorm_prior=0.5)
    status = work(agent_copy, once=True, device="cpu")[0]
    assert status["id"] == jid and status["status"] == "done", status
    refit = json.loads((agent_copy / "jobs" / str(jid) / "refit.json").read_text())
    assert refit["xnorm_epochs_on_tail"] in (1, 2) and refit["xnorm_epochs"] == refit["xnorm_epochs_on_tail"]
    assert refit["xnorm_prior"] == 0.5  # the refit's fit took the prior too
    assert json.loads((agent_copy / "jobs" / str(jid) / "train.json").read_text())["xnorm_fit"]["prior"] == 0.5
    with pytest.raises(ValueError, match="refit_epochs"):
        JobConfig(refit_epochs="test")
    for bad in (0, 1.5, True, "0.5"):
        with pytest.raises(ValueError, match="xnorm_prior"):
            JobConfig(xnorm_prior=bad)


def test_adabn_folded_into_the_affine_normalises_as_the_mixed_statistics_would(model):
    # a set carrying adabn_pairs gives the X maps of the X branch whose running statistics are
    # (1 - prior) source + prior buffer; prior 0 is the branch's own normalisation
    rng = np.random.default_rng(0)
    frames = [Sample("a", rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8),
                     rng.integers(100, 255, (SIZE, SIZE), dtype=np.uint8),  # a brighter X than the source's
                     np.zeros((0, 4), np.float32), np.zeros((0,), np.int64)) for _ in range(6)]
    ps = prepare_samples(frames, len(frames), SIZE, model.class_names)
    t = torch.rand(2, 3, SIZE, SIZE)
    model.put_set("same", model.bank["agnostic"].with_xnorm(adabn_pairs(model, ps, 0.0, batch_size=3)), replace=True)
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(model.x_maps(t), model.x_maps(t, ["same"] * 2)))
    before = [(b.running_mean.clone(), b.running_var.clone()) for b in model.x_norm_layers()]
    model.put_set("adapted", model.bank["agnostic"].with_xnorm(adabn_pairs(model, ps, 0.7, batch_size=3)), replace=True)
    assert all(torch.equal(b.running_mean, m) and torch.equal(b.running_var, v)
               for b, (m, v) in zip(model.x_norm_layers(), before))  # the model is unchanged
    ref = copy.deepcopy(model)
    layers = [b for m in (ref.x.backbone, ref.x.fpn) for b in m.modules() if isinstance(b, torch.nn.BatchNorm2d)]
    for b in layers:
        b.reset_running_stats()
        b.momentum = None
        b.train()
    with torch.no_grad():
        for i in (0, 3):  # adabn_pairs' batches of 3
            bt = make_batch(ps, range(i, i + 3))
            ref.x.fpn(list(ref.x.backbone(ref.normalize_x(bt.x))))
    for b, (m0, v0) in zip(layers, before):
        b.running_mean.mul_(0.7).add_(0.3 * m0)
        b.running_var.mul_(0.7).add_(0.3 * v0)
        b.eval()
    got, want = model.x_maps(t, ["adapted"] * 2), ref.x_maps(t)
    assert not torch.allclose(got[0], model.x_maps(t)[0], atol=1e-3)  # the statistics moved the maps
    assert all(torch.allclose(a, b, atol=1e-4, rtol=1e-4) for a, b in zip(got, want))
    with pytest.raises(ModelError, match="prior"):
        adabn_pairs(model, ps, 1.5)
    with pytest.raises(ModelError, match="at least 2 frames"):
        adabn_pairs(model, ps.subset([0]), 0.5)
