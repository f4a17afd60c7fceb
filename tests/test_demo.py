"""`rgbx demo --plan tiny`, the README's first command at smoke size, through adapt.cli.main:
from an empty folder it trains, drives into the unseen night, runs one job to its gate, reports; a second
run in the same folder reuses the base stack and prints the same figures (seeded end to end);
bad options end in one error line and write nothing."""
from __future__ import annotations

import json

import pytest
import torch

from test_cli_agent import run_cli


@pytest.fixture(scope="module")
def threads():
    # one thread: on 2 cores shared with other work, 2 torch threads were far slower (test_loso.py)
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def test_demo_from_an_empty_folder_runs_one_job_and_repeats_itself(tmp_path, capsys, threads):
    work = tmp_path / "work"
    code, out, err = run_cli(capsys, "demo", "--plan", "tiny", "--work", work, "--json", "--device", "cpu")
    assert code == 0, err[-2000:]
    res = json.loads(out.strip().splitlines()[-1])
    assert res["hidden"] == "night" and res["plan"] == "tiny" and res["test_frames"] > 0
    assert res["stack"] == "retrained"  # the zoo ships no tiny stack: trained in the work folder
    # one job ran to its gate; at tiny size (mAP below 0.1) whether its set beats the fallback
    # and x-adapter is noise, so either verdict is fine as long as the bank agrees with it
    assert res["job"]["status"] in ("done", "rejected")
    assert (res["job"]["scene"] in res["bank"]) == (res["job"]["status"] == "done")
    assert res["bank"][:2] == ["agnostic", "x-adapter"] and "night" not in res["bank"]
    assert sum(res["routing_after"]["night"].values()) == res["test_frames"]
    assert res["unknown_set"] == "x-adapter" and res["on_road_map50"]["night"]["frames"] > 0
    assert (work / "models-without-night" / "model.json").is_file()
    code, out2, err2 = run_cli(capsys, "demo", "--plan", "tiny", "--work", work, "--json", "--device", "cpu")
    assert code == 0, err2[-2000:]
    again = json.loads(out2.strip().splitlines()[-1])
    assert "train base stack" in err2 and again["seconds"]["train base stack (cached after the first run)"] < 60
    for key in ("map50_hidden", "routing_after", "job", "bank", "candidates", "on_road_map50"):
        assert again[key] == res[key], key


@pytest.mark.parametrize("args, what", [(["--hidden", "rain"], "rain"), (["--plan", "huge"], "huge"),
                                        (["--labels", "maybe"], "maybe")])
def test_demo_bad_options_write_nothing(tmp_path, capsys, args, what):
    code, out, err = run_cli(capsys, "demo", "--work", tmp_path / "w", *args)
    assert code == 2 and what in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "w").exists()
