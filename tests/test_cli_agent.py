"""`rgbx drive`, `rgbx worker`, `rgbx monitor fit|eval` through adapt.cli.main: JSON output,
worker mode, and bad inputs (one `rgbx: error:` line, exit 2, nothing created or lost)."""
from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pytest

from adapt.agent.runtime import Agent
from adapt.cli import main
from conftest import DRIVE_SEGMENTS, SIZE, agent_config
from memory.store import Store
from scenarios.paired import write_paired


def run_cli(capsys, *args) -> tuple[int, str, str]:
    capsys.readouterr()
    code = 0
    try:
        main([str(a) for a in args])
    except SystemExit as e:
        code = e.code or 0
    out, err = capsys.readouterr()
    return code, out, err


SHORT = (("day", 10), ("fog", 40), ("day", 10))


def spec_file(tmp_path: Path, segments=DRIVE_SEGMENTS, name: str = "d") -> Path:
    p = tmp_path / f"{name}.json"
    p.write_text(json.dumps({"name": name, "seed": 0, "size": SIZE,
                             "segments": [{"scene": s, "frames": n} for s, n in segments]}))
    return p


def assert_one_error_line(code: int, err: str, *words: str) -> None:
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("rgbx: error:"), (code, err)
    for w in words:
        assert w in lines[0], lines[0]


def test_drive_worker_mode_only_enqueues_then_worker_runs(agent_world, tmp_path, capsys):
    agent = tmp_path / "agent"
    Agent(agent_world.models, agent, agent_config(), adapt="off", device="cpu").close()  # saves the test config
    code, out, err = run_cli(capsys, "drive", "--models", agent_world.models, "--agent", agent,
                             "--drive", spec_file(tmp_path, SHORT), "--adapt", "worker", "--device", "cpu", "--json")
    assert code == 0, err
    summary = json.loads(out)  # ONE object on stdout
    assert summary["frames"] == sum(n for _, n in SHORT)
    assert 30 <= summary["flagged"] <= 45
    (job,) = summary["jobs"]
    assert {"id", "status", "scene"} <= set(job) and job["status"] == "pending"
    assert summary["bank"] == ["agnostic", "x-adapter", "day", "night"]
    with Store.open(agent, create=False) as st:
        assert st.bank.active() == [] and st.jobs.get(job["id"]).params["job"]["labels"] == "gt"

    code, out, err = run_cli(capsys, "worker", agent, "--once", "--device", "cpu", "--json")
    assert code == 0, err
    got = json.loads(out)
    assert got.pop("env")["cpu"]  # every --json report says where it ran
    assert got == {"jobs": [{"id": job["id"], "status": "done"}]}

    # a restarted agent starts with the adapted bank
    code, out, err = run_cli(capsys, "drive", "--models", agent_world.models, "--agent", agent, "--drive",
                             spec_file(tmp_path, [("day", 2)], "short"), "--adapt", "worker", "--device", "cpu",
                             "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["frames"] == 2 and summary["bank"][-1] == "new-1" and summary["scenes"][-1] == "new-1"
    assert [j["status"] for j in summary["jobs"]] == ["done"] and summary["jobs"][0]["scene"] == "new-1"


def test_drive_spec_with_an_unknown_scene(agent_world, tmp_path, capsys):
    code, out, err = run_cli(capsys, "drive", "--models", agent_world.models, "--agent", tmp_path / "agent",
                             "--drive", spec_file(tmp_path, [("day", 3), ("lava", 3)]))
    assert_one_error_line(code, err, "lava", "segment 1")
    assert out == "" and not (tmp_path / "agent").exists()


@pytest.mark.parametrize("missing", ["classifier.safetensors", "monitor.json"])
def test_models_dir_missing_a_part(agent_world, tmp_path, capsys, missing):
    models = agent_world.copy_models(tmp_path / "models")
    (models / missing).unlink()
    code, out, err = run_cli(capsys, "drive", "--models", models, "--agent", tmp_path / "agent",
                             "--drive", spec_file(tmp_path, [("day", 3)]))
    assert_one_error_line(code, err, missing)
    assert not (tmp_path / "agent").exists()


def test_pair_size_mismatch_mid_stream_keeps_earlier_frames(agent_world, drive_frames, tmp_path, capsys):
    src = write_paired(tmp_path / "pairs", drive_frames[:8], agent_world.class_names)
    bad = src / "x" / f"{drive_frames[5].name}.png"  # the 6th pair in frame order
    cv2.imwrite(str(bad), np.zeros((SIZE // 2, SIZE // 2), np.uint8))
    agent = tmp_path / "agent"
    code, out, err = run_cli(capsys, "drive", "--models", agent_world.models, "--agent", agent,
                             "--source", src, "--device", "cpu")
    assert_one_error_line(code, err, bad.name, "does not match")
    with Store.open(agent, create=False) as st:
        assert st.frame_count() == 5
        assert [f.frame_index for f in st.frames()] == [0, 1, 2, 3, 4]
        assert st.integrity_check() == "ok"
    con = sqlite3.connect(agent / "store.db")
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()


def test_drive_needs_exactly_one_source(agent_world, tmp_path, capsys):
    code, _, err = run_cli(capsys, "drive", "--models", agent_world.models, "--agent", tmp_path / "agent")
    assert code == 2 and "exactly one of --drive" in err
    assert not (tmp_path / "agent").exists()


def test_monitor_eval_json_has_auroc_and_fpr95_per_score(agent_world, capsys):
    code, out, err = run_cli(capsys, "monitor", "eval", "--models", agent_world.models, "--data",
                             agent_world.stills, "--device", "cpu", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["known"] == ["day", "night"] and list(res["per_scene"]) == ["fog"]
    for table in (res["per_scene"]["fog"], res["all"]):
        assert {"msp", "energy", "mahalanobis", "knn"} <= set(table)
        for m in table.values():
            assert 0.0 <= m["auroc"] <= 1.0 and 0.0 <= m["fpr95"] <= 1.0
    assert res["per_scene"]["fog"]["mahalanobis"]["auroc"] >= 0.9  # random backbone: pooled features see fog


def test_monitor_fit_json_rewrites_the_monitor(agent_world, tmp_path, capsys):
    models = agent_world.copy_models(tmp_path / "models")
    code, out, err = run_cli(capsys, "monitor", "fit", "--models", models, "--data", agent_world.known,
                             "--score", "knn", "--tpr", "0.9", "--device", "cpu", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["score"] == "knn" and res["val_frames"] == 96 and res["tpr_achieved"] >= 0.9
    saved = json.loads((models / "monitor.json").read_text())
    assert saved["config"]["score"] == "knn" and saved["config"]["tpr"] == 0.9


def test_source_folder_that_does_not_exist(agent_world, tmp_path, capsys):
    code, out, err = run_cli(capsys, "drive", "--models", agent_world.models, "--agent", tmp_path / "agent",
                             "--source", tmp_path / "nowhere")
    assert_one_error_line(code, err, "nowhere")
    assert not (tmp_path / "agent").exists()


def test_worker_on_a_directory_without_a_store(tmp_path, capsys):
    (tmp_path / "agent").mkdir()
    code, out, err = run_cli(capsys, "worker", tmp_path / "agent", "--once")
    assert_one_error_line(code, err)
    assert list((tmp_path / "agent").iterdir()) == []


def test_adapt_queues_and_runs_a_job_for_a_labelled_candidate(agent_world, drive_frames, tmp_path, capsys):
    """--labels none buffers only; `rgbx adapt AGENT CAND --labels gt --run` then trains that candidate."""
    from memory.store import Store

    ag = Agent(agent_world.models, tmp_path / "agent", agent_config(labels="none"), adapt="inline", device="cpu")
    try:
        for s in drive_frames[25:70]:
            ag.step(s)
    finally:
        ag.close()
    with Store.open(tmp_path / "agent", create=False) as st:
        (cand,) = st.candidates.list()
    code, _, err = run_cli(capsys, "adapt", tmp_path / "agent", 99)
    assert code == 2 and err.strip().startswith("rgbx: error:") and len(err.strip().splitlines()) == 1
    code, out, err = run_cli(capsys, "adapt", tmp_path / "agent", cand.id, "--labels", "gt", "--run",
                             "--device", "cpu", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["candidate"] == cand.id and res["status"] == "done"
    with Store.open(tmp_path / "agent", create=False) as st:
        job = st.jobs.get(res["job"])
        assert job.params["job"]["labels"] == "gt" and job.candidate_id == cand.id
        assert [e.name for e in st.bank.active()] == [f"new-{job.id}"]
