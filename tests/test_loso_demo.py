"""Leave-one-scene-out at demo size, deploy protocol, from the shipped stacks (adapt/zoo.py): the
oracle and each hidden scene's baseline come from the zoo, so the test drives, adapts and scores
without training a detector.

Asserted is what the shipped stacks support beyond noise: the oracle leads the baseline's
fallback on the hidden scene beyond its paired interval (there is something to recover), the
monitor flags the scene (AUROC 1.000 measured), a candidate opens in the hidden segment and its
job's outcome is recorded, and known scenes stay inside their intervals. Whether the job's set
beats the fallback is not asserted: that is the open question of the adaptation work
(docs/results/zoo.md), and a test must not assert it either way.
"""
from __future__ import annotations

import json
import time

import pytest
import torch

from adapt import zoo
from adapt.novelty.monitor import MonitorConfig
from adapt.study.loso import run_loso
from scenarios.loso import get_plan

PLAN = get_plan("demo")
# hidden scenes whose oracle leads the fallback beyond the interval (measured on the shipped stacks)
CANDIDATES = ("night", "fog")
HIDDEN = [h for h in CANDIDATES if zoo.stack_name("demo", h) in zoo.shipped()]
REASON = "the zoo ships no demo-oracle stack (rgbx zoo train demo-oracle)"

pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    "demo-oracle" not in zoo.shipped() or not HIDDEN, reason=REASON)]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("loso-demo")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        res = run_loso(PLAN, HIDDEN, ["gt"], out, protocol="deploy", device="cpu")
    finally:
        torch.set_num_threads(threads)
    print(f"\ndemo LOSO from the zoo ({', '.join(HIDDEN)}): {time.perf_counter() - t0:.0f} s; stages {res['seconds']}")
    return out, res


def test_every_base_stack_came_from_the_zoo(study):
    _, res = study
    assert res["stacks"] == {"oracle": "demo-oracle", **{h: zoo.stack_name("demo", h) for h in HIDDEN}}
    base = {k: v for k, v in res["seconds"].items() if "base stack" in k}
    assert len(base) == 1 + len(HIDDEN) and max(base.values()) < 60, base  # copied, not trained (about 30 min each)


@pytest.mark.parametrize("h", HIDDEN)
def test_the_oracle_leads_the_fallback_on_the_hidden_scene(study, h):
    gap = study[1]["runs"][h]["arms"]["gt"]["oracle_gap_hidden"]
    assert gap["ci95"][0] > 0.05, gap  # night +0.18 [+0.12, +0.24], fog +0.17 [+0.11, +0.24] on the shipped stacks


@pytest.mark.parametrize("h", HIDDEN)
def test_the_hidden_scene_is_flagged_and_opens_a_candidate_with_a_recorded_job(study, h):
    run = study[1]["runs"][h]
    assert run["novelty"]["auroc"] >= 0.95 and run["novelty"]["fpr95"] <= 0.10, run["novelty"]
    r = run["arms"]["gt"]
    hid = [s for s in r["drive"]["segments"] if s["hidden"]][0]
    # a job needs trigger_frames buffered frames, k - 1 of them from before the unknown state began;
    # once an accepted one lands the rest is a known scene (night 0.70, fog, rejected, 0.97 measured)
    k = MonitorConfig.from_dict(dict(PLAN.hysteresis)).k
    before = [s for s in r["drive"]["segments"] if s["start"] < hid["start"]]
    assert r["candidates_hidden"] >= 1, r["drive"]["segments"]
    assert hid["flagged"] >= (PLAN.trigger_frames - k + 1) / PLAN.hidden_frames, r["drive"]["segments"]
    assert hid["flagged"] > max(s["flagged"] for s in before), r["drive"]["segments"]
    assert r["jobs"] and all(j["status"] in ("done", "rejected") for j in r["jobs"]), r["jobs"]
    assert r["job_status"] in ("done", "rejected") and r["gate"], r["gate"]
    assert (run["recovery"] is None) == (not r["new_sets"]), (run["recovery"], r["new_sets"])


@pytest.mark.parametrize("h", HIDDEN)
def test_known_scenes_stay_inside_their_intervals(study, h):
    run = study[1]["runs"][h]
    f = run["arms"]["gt"]["forgetting"]
    for s in run["known"]:
        ci = f["ci95_before"][s]
        assert ci[0] - 0.01 <= f["after"][s] <= ci[1] + 0.01, (s, f["before"][s], f["after"][s], ci)
    cls = run["old_scene_cls_acc"]
    assert cls["before"] - cls["after"] <= 0.02, cls


def test_results_json_records_stacks_env_and_intervals(study):
    out, res = study
    saved = json.loads((out / "results.json").read_text())
    assert saved["protocol"] == "deploy" and saved["stacks"] == res["stacks"] and saved["env"]["cpu"]
    for h in HIDDEN:
        r = saved["runs"][h]
        assert {"agnostic", "adaptive", "after", "oracle", "x-adapter"} <= set(r["map50_hidden"])
        assert set(r["arms"]["gt"]["paired"]) >= {"hidden_vs_baseline_agnostic", "all_vs_baseline_adaptive"}
    assert "Base stacks: oracle from the zoo (demo-oracle)" in (out / "report.md").read_text()
