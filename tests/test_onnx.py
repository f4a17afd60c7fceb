"""The stack on ONNX Runtime gives what eager torch gives: raw head outputs within 1e-3 and
mAP@0.5 per mode within 0.002 (also through `rgbx eval --runtime onnx`), on the shipped
night-deploy stack and freshly rendered stills; `rgbx export` writes checked graphs with a
manifest and refuses a folder that is not one."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("onnxruntime")

from adapt.cli import main  # noqa: E402
from adapt.zoo import STACKS  # noqa: E402
from detector.checkpoint import load_models  # noqa: E402
from detector.coco import score_prepared  # noqa: E402
from detector.data import make_batch, prepare  # noqa: E402
from detector.errors import ModelError  # noqa: E402
from detector.onnx_runtime import MODES, OnnxDetector, export  # noqa: E402

STACK = STACKS / "demo-deploy-night"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from scenarios.paired import PairedDataset
    from scenarios.world import render_dataset

    model = load_models(STACK, "cpu").eval()
    out = tmp_path_factory.mktemp("onnx")
    export(model, out / "graphs", STACK)
    stills = render_dataset(out / "stills", ["day", "night", "fog"], 12, size=model.image_size, seed=11,
                            classes=model.class_names)
    return model, OnnxDetector(model, out / "graphs", threads=1), PairedDataset(stills), out


def test_eval_on_onnx_runtime_gives_eagers_map_per_mode(exported, capsys):
    """`rgbx eval --runtime onnx` (every mode but late) against `rgbx eval` on the same stills."""
    *_, out = exported
    args = ["eval", "--models", str(STACK), "--data", str(out / "stills"), "--split", "all", "--n-boot", "0",
            "--modes", "rgb,x,agnostic,adaptive,x-adapter", "--device", "cpu", "--json"]
    main(args)
    eager = json.loads(capsys.readouterr().out)
    main(args + ["--runtime", "onnx", "--onnx", str(out / "graphs")])
    ort = json.loads(capsys.readouterr().out)
    assert ort["runtime"] == "onnx" and eager["runtime"] == "torch"
    for mode in ("rgb", "x", "agnostic", "adaptive", "x-adapter"):
        for scene, v in eager["map50"][mode].items():
            assert abs(v - ort["map50"][mode][scene]) <= 0.002, (mode, scene, v, ort["map50"][mode][scene])
    assert ort["routing"] == eager["routing"] and ort["classifier_top1"] == eager["classifier_top1"]
    with pytest.raises(SystemExit) as e:
        main(args[:-1] + ["--modes", "late", "--runtime", "onnx", "--onnx", str(out / "graphs")])
    assert e.value.code == 2 and "does not run mode 'late'" in capsys.readouterr().err


def test_raw_outputs_and_map_per_mode_match_eager(exported):
    model, onnx, ds, _ = exported
    ps = prepare(ds, None, model.image_size)
    batches = [make_batch(ps, range(i, min(len(ps), i + 8))) for i in range(0, len(ps), 8)]
    for mode in MODES:
        eager, ort = [], []
        for b in batches:
            scale = torch.from_numpy(1.0 / ps.scale[b.index])
            cls, box, _probs, names = onnx.raw(b.rgb, b.x, mode)
            with torch.no_grad():
                out = model.predict(b.rgb, b.x, mode, img_scale=scale)
                r, t = model.inputs(b.rgb, b.x)
                rb = model.backbone("rgb", r)
                if mode == "rgb":
                    ref = model.branch_outputs("rgb", model.bifpn("rgb", rb))
                elif mode == "x":
                    ref = model.branch_outputs("x", model.bifpn("x", model.backbone("x", t)))
                else:
                    from detector.model import Features

                    assert names == [o.set_name for o in out]
                    ref = model.head_outputs(model.fuse(Features(model.bifpn("rgb", rb), model.x_maps(t, names), None),
                                                        names), names)
            diff = max(float((a - e).abs().max()) for a, e in zip(cls + box, list(ref[0]) + list(ref[1])))
            assert diff < 1e-3, (mode, diff)
            eager += out
            ort += onnx.predict(b.rgb, b.x, mode, img_scale=scale)
        m_eager = score_prepared(ps, eager).stats()["map50"]
        m_onnx = score_prepared(ps, ort).stats()["map50"]
        assert m_eager > 0.1, (mode, m_eager)  # a trained stack: the comparison means something
        assert abs(m_eager - m_onnx) <= 0.002, (mode, m_eager, m_onnx)


def test_a_set_with_its_own_x_and_head_normalisation_runs_on_onnx_as_on_torch(tmp_path):
    from detector.model import Features, RGBXDetector

    torch.manual_seed(0)
    m = RGBXDetector.from_preset("tiny", ["person", "car"], image_size=64)
    m.add_set("agnostic")
    m.eval()
    moved = lambda layers: [(b.weight.detach() * 1.3, b.bias.detach() + 0.2) for b in layers]  # noqa: E731
    m.put_set("own", m.bank["agnostic"].with_xnorm(moved(m.x_norm_layers()), moved(m.head_norm_layers())))
    export(m, tmp_path)
    onnx = OnnxDetector(m, tmp_path, threads=1)
    assert {"x@own", "head@own"} <= set(onnx.sessions)
    rgb, x = torch.rand(4, 3, 64, 64), torch.rand(4, 1, 64, 64)
    names = ["own", "agnostic", "own", "agnostic"]
    with torch.no_grad():
        r, t = m.inputs(rgb, x)
        rb = m.backbone("rgb", r)
        ref = m.head_outputs(m.fuse(Features(m.bifpn("rgb", rb), m.x_maps(t, names), None), names), names)
        plain = m.head_outputs(m.fuse(Features(m.bifpn("rgb", rb), m.x_maps(t, names), None), names))
    *rgb_maps, _pooled = onnx._run("rgb", r.numpy())
    cls, box = onnx.fused_outputs(rgb_maps, t.numpy(), names)
    assert max(float((a - e).abs().max()) for a, e in zip(cls + box, list(ref[0]) + list(ref[1]))) < 1e-3
    assert float((ref[0][0][0] - plain[0][0][0]).abs().max()) > 1e-2  # the head's own normalisation changed it
    assert float((ref[0][0][1] - plain[0][0][1]).abs().max()) < 1e-5  # and only for its own frames
    man = json.loads((tmp_path / "manifest.json").read_text())
    for key in ("graphs", "sha256"):
        man[key].pop("head@own")  # an export from before the set carried its head's normalisation
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelError, match="no head@own graph"):
        OnnxDetector(m, tmp_path, threads=1)
    export(m, tmp_path / "again")
    m.put_set("own", m.bank["agnostic"], replace=True)  # the set lost its own normalisation since
    with pytest.raises(ModelError, match="a stale x@own graph"):
        OnnxDetector(m, tmp_path / "again", threads=1)


def test_export_command_writes_checked_graphs_and_refuses_a_foreign_folder(tmp_path, capsys):
    main(["export", "--models", str(STACK), "--out", str(tmp_path / "onnx"), "--json"])
    m = json.loads(capsys.readouterr().out)
    assert m["opset"] == 17 and {"rgb", "x", "head", "classifier", "set@agnostic"} <= set(m["graphs"])
    assert all((tmp_path / "onnx" / f).is_file() for f in m["graphs"].values())
    assert m["sources"] and all(len(h) == 64 for h in m["sha256"].values())
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit) as e:
        main(["export", "--models", str(STACK), "--out", str(foreign)])
    assert e.value.code == 2 and "not an rgbx ONNX export" in capsys.readouterr().err
    assert [p.name for p in foreign.iterdir()] == ["keep.txt"]
    graph = tmp_path / "onnx" / m["graphs"]["head"]
    graph.write_bytes(graph.read_bytes() + b"\0")  # an edited graph is refused, never run
    with pytest.raises(Exception, match="sha256"):
        OnnxDetector(load_models(STACK, "cpu"), tmp_path / "onnx")


def test_a_mode_it_does_not_run_is_refused(exported):
    model, onnx, *_ = exported
    with pytest.raises(Exception, match="modes"):
        onnx.raw(torch.rand(1, 3, model.image_size, model.image_size), torch.rand(1, 1, model.image_size,
                 model.image_size), "late")
    assert np.isfinite(onnx.raw(torch.rand(1, 3, model.image_size, model.image_size),
                                torch.rand(1, 1, model.image_size, model.image_size), "adaptive")[0][0].numpy()).all()


def test_the_agent_drives_on_onnx_runtime_as_on_torch(tmp_path):
    """Same frames through an agent on each runtime: the same scenes, routes and novelty states,
    novelty scores and confidences within float noise; bad runtime names are refused."""
    from adapt.agent.runtime import Agent
    from adapt.study.agent_bench import _frames

    frames = _frames("night", 6, 128, seed=5) + _frames("day", 6, 128, seed=6)
    runs = {}
    for rt in ("torch", "onnx"):
        with Agent(STACK, tmp_path / rt, adapt="off", device="cpu", runtime=rt) as agent:
            runs[rt] = [agent.step(s) for s in frames]
            if rt == "onnx":
                onnx_dir = agent._onnx_dir
                assert onnx_dir.is_dir()
        if rt == "onnx":
            assert not onnx_dir.exists()  # the agent's own export goes with it
    for a, b in zip(runs["torch"], runs["onnx"]):
        assert (a.scene, a.set_name, a.state) == (b.scene, b.set_name, b.state)
        assert b.confidence == pytest.approx(a.confidence, abs=1e-4)
        assert b.novelty == pytest.approx(a.novelty, rel=1e-3)
    with pytest.raises(Exception, match="runtime"):
        Agent(STACK, tmp_path / "bad", adapt="off", device="cpu", runtime="tensorrt")
    assert not (tmp_path / "bad").exists()


def test_a_job_exports_its_entrys_graphs_and_the_agent_runs_them(agent_world, drive_frames, tmp_path):
    """An accepted job writes its set's and grown classifier's graphs beside the entry before it
    registers (their sha256 in the entry); the agent on ONNX Runtime loads them at its hot
    reload instead of exporting the stack again, and they give the eager model's outputs."""
    from conftest import agent_config

    from adapt.agent.runtime import Agent
    from adapt.bank_files import SET_KIND
    from detector.checkpoint import file_sha256
    from detector.data import to_unit
    from detector.model import Features

    lines: list[str] = []
    with Agent(agent_world.models, tmp_path / "agent", agent_config(), adapt="inline", device="cpu",
               runtime="onnx", log=lines.append) as ag:
        jobs = [j for s in drive_frames[25:75] for j in ag.step(s).jobs]
        (jid,) = jobs
        assert ag.store.jobs.get(jid).status == "done", ag.store.jobs.get(jid).error
        (entry,) = ag.store.bank.active(SET_KIND)
        graphs = entry.metrics["onnx"]
        assert {"set", "classifier"} <= set(graphs)
        assert all(file_sha256(ag.store.root / g["file"]) == g["sha256"] for g in graphs.values())
        ag.step(drive_frames[75])  # the reload happened after the job; this frame runs the new bank
        runtime = [line for line in lines if line.startswith("onnx runtime:")]
        assert len(runtime) == 2 and "exported" in runtime[0], runtime  # the stack once, at the start
        assert "bank entries' graphs loaded" in runtime[1], runtime
        assert any(f"register: {len(graphs)} ONNX graphs exported" in line for line in lines), lines
        name, m = entry.name, ag.model
        rgb = to_unit(np.stack([s.rgb for s in drive_frames[40:44]]))
        x = to_unit(np.stack([s.x for s in drive_frames[40:44]]))
        cls, box, probs, _ = ag.onnx.raw(rgb, x, f"fixed:{name}")
        with torch.no_grad():
            r, t = m.inputs(rgb, x)
            rb = m.backbone("rgb", r)
            ref = m.head_outputs(m.fuse(Features(m.bifpn("rgb", rb), m.x_maps(t, [name] * 4), None), [name] * 4),
                                 [name] * 4)
            ref_probs = torch.softmax(m.classifier(m.pool(rb, r)), dim=1)
        assert max(float((a - e).abs().max()) for a, e in zip(cls + box, list(ref[0]) + list(ref[1]))) < 1e-3
        assert probs.shape[1] == len(m.scenes) == 3 and float((probs - ref_probs).abs().max()) < 1e-4
