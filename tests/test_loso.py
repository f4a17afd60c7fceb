"""Leave-one-scene-out as an integration test: the `tiny` plan, two hidden scenes, the paper
protocol (detectors trained once in the oracle and shared), `gt` labels.

One module-scoped run of `run_loso` feeds every assertion; the CLI test reruns the same study in
the same folder, so it also checks that every stage is cached (a rerun only rewrites the report).
A plumbing test, not evidence: at this size every mAP@0.5 is below 0.1 on 18 test stills per
scene, so it asserts only what holds far beyond noise (the hidden scene is flagged, one
candidate opens, a job adds a set, the old scenes stay inside their intervals) and that every
figure is recorded; routing and mAP claims belong to demo-size studies.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from adapt.study.loso import arm_recovery, recovery, resolve_hidden, run_loso
from adapt.novelty.monitor import MonitorConfig
from adapt.study.loso_report import compare
from adapt.study.stages import agent_config
from scenarios.errors import DataError
from scenarios.loso import PLANS, get_plan

# night and day: the first scenes whose loop worked at this size. In a development run with style
# statistics (docs/results/loso-tiny.md) fog and snow were novel too (AUROC 1.000), but their jobs
# were rejected by the classifier-drop gate (0.022 > 0.02). A regression test, not a benchmark claim.
HIDDEN = ["night", "day"]
PLAN = "tiny"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    # RGBX_TEST_LOSO_DIR keeps the study between runs (development: the cached stages make a rerun fast)
    keep = os.environ.get("RGBX_TEST_LOSO_DIR")
    out = Path(keep) if keep else tmp_path_factory.mktemp("loso")
    # one thread: on 2 cores shared with other work, 2 torch threads ran a detector epoch 20-40x
    # slower than one (213 s vs 4.7 s, measured while other tests ran)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        res = run_loso(get_plan(PLAN), HIDDEN, ["gt"], out, protocol="paper", device="cpu")
    finally:
        torch.set_num_threads(threads)
    print(f"\ntiny LOSO ({', '.join(HIDDEN)}): {time.perf_counter() - t0:.0f} s; stages {res['seconds']}")
    return out, res


def _run(study, h):
    return study[1]["runs"][h]


# ------------------------------------------------------------------------------ pure helpers
@pytest.mark.parametrize("name", sorted(PLANS))
def test_every_plans_overrides_build_the_configs_they_override(name):
    # scenarios may not import adapt, so a plan's job and monitor overrides are dicts: checked here
    plan = get_plan(name)
    assert agent_config(plan, "gt").job.seed == plan.seed
    MonitorConfig.from_dict(dict(plan.hysteresis))
    with pytest.raises(ValueError, match="job config"):
        agent_config(plan.with_(job={**plan.job, "refti": True}), "gt")
    with pytest.raises(ValueError, match="set by the plan's own fields"):
        agent_config(plan.with_(job={**plan.job, "seed": 3}), "gt")


def test_recovery_is_null_without_anything_to_recover():
    assert recovery(0.6, 0.4, 0.6) == 1.0
    assert recovery(0.5, 0.4, 0.6) == 0.5
    assert recovery(0.5, 0.4, 0.4) is None  # oracle == baseline: undefined, not 0 or inf
    assert recovery(0.5, 0.4, 0.3) is None
    assert recovery(None, 0.4, 0.6) is None


def test_an_arm_that_added_no_set_recovers_nothing():
    lead, none_ = {"delta": 0.2, "ci95": [0.1, 0.3]}, {"delta": 0.01, "ci95": [-0.02, 0.04]}
    assert arm_recovery(0.5, 0.4, 0.6, lead, ["new-1"]) == (0.5, None)
    # a rejected job: the baseline's own classifier routing beat its fallback, which is no recovery
    assert arm_recovery(0.5, 0.4, 0.6, lead, []) == (None, "nothing_adapted")
    assert arm_recovery(0.5, 0.4, 0.41, none_, ["new-1"]) == (None, "no_oracle_gap")
    assert arm_recovery(0.5, 0.4, 0.4, None, ["new-1"]) == (None, "no_oracle_gap")


def test_gaps_inside_an_interval_are_ties():
    assert compare(0.50, [0.45, 0.55], 0.52, [0.47, 0.57]) == "tie"
    assert compare(0.70, [0.65, 0.75], 0.50, [0.45, 0.55]) == "higher"
    assert compare(0.50, [0.45, 0.55], 0.70, [0.65, 0.75]) == "lower"


def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys):
    from adapt.cli import main

    with pytest.raises(DataError, match="rain"):
        resolve_hidden(get_plan(PLAN), "rain")
    out = tmp_path / "report"
    for args, what in ((["--hide", "rain"], "rain"), (["--plan", "huge"], "huge"), (["--protocol", "lab"], "lab"),
                       (["--labels", "weak"], "weak"), (["--device", "tpu"], "tpu"), (["--only", "half"], "half"),
                       (["--only", "baselines", "--protocol", "paper"], "--only baselines")):
        with pytest.raises(SystemExit) as e:
            main(["loso", "--out", str(out), *args])
        assert e.value.code == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and what in lines[0] and lines[0].startswith("rgbx: error:"), lines
        assert not out.exists()


# ------------------------------------------------------------------------------- the study
@pytest.mark.parametrize("h", HIDDEN)
def test_hidden_scene_is_novel(study, h):
    nov = _run(study, h)["novelty"]
    assert nov["auroc"] >= 0.95 and nov["fpr95"] <= 0.10, nov  # 1.000 / 0.000 measured with style statistics


# Before a stretch that the classifier calls a job-made scene reopened that scene's candidate,
# tiny day opened a second one here: the monitor refitted after the first job (80 frames from
# frame 67) scored the rest of the day segment at 115-181 against its threshold of 120.
@pytest.mark.parametrize("h", HIDDEN)
def test_one_candidate_for_the_hidden_segment(study, h):
    r = _run(study, h)["arms"]["gt"]
    assert r["candidates_hidden"] == 1, r["drive"]["segments"]


@pytest.mark.parametrize("h", HIDDEN)
def test_no_candidate_in_known_segments_and_hidden_frames_flagged_far_more(study, h):
    r = _run(study, h)["arms"]["gt"]
    assert r["candidates_known"] == 0, r["drive"]["segments"]
    hid = [s for s in r["drive"]["segments"] if s["hidden"]][0]
    known = [s for s in r["drive"]["segments"] if not s["hidden"]]
    # pooled over known frames: the segment after the hidden one carries the monitor's exit latency
    known_flagged = sum(s["flagged"] * (s["end"] - s["start"]) for s in known) / sum(s["end"] - s["start"] for s in known)
    assert hid["flagged"] > known_flagged + 0.3, r["drive"]["segments"]


@pytest.mark.parametrize("h", HIDDEN)
def test_a_job_adapts_a_new_set_into_the_bank(study, h):
    r = _run(study, h)["arms"]["gt"]
    # at least one accepted job; one new scene in the bank per candidate of the hidden segment at
    # most (a refinement of a reopened candidate gives its scene a new version, not a new scene)
    done = [j["status"] for j in r["jobs"]].count("done")
    assert 1 <= len(r["new_sets"]) <= min(done, r["candidates_hidden"]), (r["jobs"], r["gate"], r["drive"]["segments"])
    assert all(s in r["bank"] for s in r["new_sets"]), r["new_sets"]
    assert r["frames_buffered"] >= get_plan(PLAN).min_frames
    assert r["labels"]["source"] == "gt" and r["labels"]["frames"] > 0 and r["labels"]["boxes"] > 0
    assert r["adapt_seconds"] > 0


# Plumbing only: at this size where the classifier sends 18 test stills, and whether mAP@0.5 below
# 0.1 rises, move with the host (night routing to new-1: 15 of 18 in docs/results/loso-tiny.md, 9
# of 18 on an AMD EPYC with AVX2 kernels; the thread check in .ci/run prints what moves). The
# claims about routing and mAP belong to studies at demo size.
@pytest.mark.parametrize("h", HIDDEN)
def test_hidden_test_routing_is_counted_over_the_bank(study, h):
    run = _run(study, h)
    r = run["arms"]["gt"]
    routing = r["routing_hidden"]
    hidden_test = sum(1 for s in json.loads((study[0] / "world" / "annotations.json").read_text())["images"]
                      if s.get("scene") == h and s.get("split") == "test")
    assert sum(routing.values()) == hidden_test > 0, routing
    assert set(routing) <= set(r["bank"]), (routing, r["bank"])
    to_new = sum(n for k, n in routing.items() if k in r["new_sets"]) / hidden_test
    assert r["routing_hidden_to_new"] == pytest.approx(to_new, abs=1e-4)


@pytest.mark.parametrize("h", HIDDEN)
def test_hidden_scene_map_is_reported_for_every_mode(study, h):
    m = _run(study, h)["map50_hidden"]
    assert all(0.0 <= m[k] <= 1.0 for k in ("agnostic", "adaptive", "after", "oracle")), m


@pytest.mark.parametrize("h", HIDDEN)
def test_old_scenes_do_not_get_worse(study, h):
    run = _run(study, h)
    f = run["arms"]["gt"]["forgetting"]
    for s in run["known"]:
        gap = abs(f["after"][s] - f["before"][s])
        ci = f["ci95_before"][s]
        assert gap <= 0.03 or (ci and ci[0] <= f["after"][s] <= ci[1]), (s, f["before"][s], f["after"][s], ci)
    cls = run["old_scene_cls_acc"]
    assert cls["before"] - cls["after"] <= 0.05, cls


def test_results_json_has_the_issue_keys(study):
    out, res = study
    saved = json.loads((out / "results.json").read_text())
    assert saved["protocol"] == "paper" and saved["plan"]["name"] == PLAN and saved["hidden"] == HIDDEN
    assert {"world", "drive", "adaptation", "count"} <= set(saved["seeds"])
    for h in HIDDEN:
        r = saved["runs"][h]
        assert r["hidden"] == h
        for k in ("auroc", "fpr95"):
            assert 0.0 <= r["novelty"][k] <= 1.0
        for key in ("map50_hidden", "map50_all"):
            assert {"agnostic", "adaptive", "after", "oracle", "rgb", "x", "x-adapter"} <= set(r[key])
        assert {"before", "after"} <= set(r["old_scene_cls_acc"])
        for k in ("recovery", "recovery_null", "adapt_seconds", "frames_buffered", "labels"):
            assert k in r
        assert r["arms"]["gt"]["labels"] == r["labels"]
        assert "trace" not in r["arms"]["gt"]  # bulky arrays stay in the arm's own files
        for f in r["arms"]["gt"]["files"]:
            assert (out / f).is_file()


def test_report_and_figures(study):
    out, _ = study
    md = (out / "report.md").read_text()
    assert "Protocol: paper" in md and "| before: baseline adaptive |" in md and "| oracle adaptive |" in md
    assert "FPR@95TPR" in md and "Backward transfer" in md and "## Goals" in md
    pngs = ["map50_bars.png"] + [f"{k}_{h}_gt.png" for h in HIDDEN for k in ("novelty", "attention")]
    for name in pngs:
        p = out / name
        assert p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"({name})" in md


def test_cli_json_rerun_resumes_from_the_cached_stages(study):
    out, res = study
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "adapt", "loso", "--plan", PLAN, "--hide", ",".join(HIDDEN),
                        "--labels", "gt", "--protocol", "paper", "--device", "cpu", "--out", str(out), "--json"],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    took = time.perf_counter() - t0
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads(p.stdout)
    assert got == json.loads((out / "results.json").read_text())
    for h in HIDDEN:
        assert got["runs"][h]["map50_hidden"] == res["runs"][h]["map50_hidden"]
        assert got["runs"][h]["novelty"] == res["runs"][h]["novelty"]
    assert took < 90, f"a rerun retrained something: {took:.0f} s"


def test_only_the_oracle_part_runs_its_stages_and_leaves_the_report_alone(study, capsys):
    from adapt.cli import main

    out, _ = study
    report = (out / "report.md").read_text()
    main(["loso", "--plan", PLAN, "--hide", ",".join(HIDDEN), "--protocol", "paper", "--device", "cpu",
          "--out", str(out), "--only", "oracle", "--json"])
    got = json.loads(capsys.readouterr().out)
    assert got["only"] == "oracle"
    assert list(got["seconds"]) == ["render world (all scenes, train/val/test)", "oracle base stack (every scene)",
                                    "evaluate oracle"]
    assert (out / "report.md").read_text() == report
