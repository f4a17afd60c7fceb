"""`rgbx agent-bench`: the job benchmark runs the product's job (X normalisation, refit) once per
--max-batches value on the same frames and reports each one's time as a ratio to the first's;
a cap of batches per epoch is kept by every fit of the job; bad values end in one line."""
from __future__ import annotations

import json

import pytest

from adapt.config import JobConfig
from adapt.errors import ConfigError
from test_cli_agent import run_cli


def test_one_job_per_max_batches_value_with_the_ratio_to_the_first(agent_world, capsys):
    code, out, err = run_cli(capsys, "agent-bench", "--models", agent_world.models, "--frames", 5, "--job-scene", "fog",
                             "--job-frames", 48, "--max-batches", "all,1", "--device", "cpu", "--json")
    assert code == 0, err[-2000:]
    res = json.loads(out.strip().splitlines()[-1])
    full, capped = res["jobs"]
    assert res["job"] == full and (full["max_batches"], capped["max_batches"]) == (None, 1)
    for j in (full, capped):
        assert j["status"] == "done" and j["module"] == "xnorm" and j["refit"], j
        assert {"train", "gate", "refit", "register"} <= set(j["steps"]) and j["steps"]["refit"] > 0
        assert 0.0 <= j["map50_held"]["new"] <= 1.0
    assert full["wall_ratio_to_first"] == 1.0 and capped["wall_ratio_to_first"] > 0
    loop = res["loop"]  # the loop bench: bare and agent frames alternate on the same 5 frames
    assert loop["frames"] == 5 and loop["bare_ms"] > 0 and loop["agent_ms"] > 0 and loop["prep_ms"] > 0
    assert set(loop["overhead_by_order"]) == {"bare_first", "agent_first"}  # each half went first on some frames
    assert None not in loop["overhead_by_order"].values()


@pytest.mark.parametrize("args, what", [(["--max-batches", "0"], "--max-batches"), (["--max-batches", "all,x"], "all,x"),
                                        (["--module", "ft"], "--module")])
def test_bad_values_end_in_one_line(capsys, tmp_path, args, what):
    code, _, err = run_cli(capsys, "agent-bench", "--models", tmp_path / "none", *args)
    assert code == 2 and what in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("bad", [0, -3, True, 2.5])
def test_job_max_batches_is_a_whole_number(bad):
    with pytest.raises(ConfigError, match="max_batches"):
        JobConfig(max_batches=bad)


def test_max_batches_cuts_every_epoch_of_a_fit():
    import torch

    from detector.config import TrainConfig
    from detector.loop import fit

    lin, seen = torch.nn.Linear(1, 1), []

    def step_loss(batch):
        seen.append(batch)
        return (lin(torch.ones(1, 1)) ** 2).sum()

    cfg = TrainConfig(max_epochs=3, patience=10, warmup_steps=1, max_batches=2)
    fit(module=lin, params=lin.parameters(), step_loss=step_loss, epoch_batches=lambda e: [(e, k) for k in range(5)],
        score=lambda: 0.5, cfg=cfg)
    assert seen == [(e, k) for e in range(3) for k in range(2)]


def test_eval_every_scores_every_nth_epoch_and_the_last_and_keeps_the_best_scored():
    import torch

    from detector.config import TrainConfig
    from detector.loop import fit

    lin, epochs_scored = torch.nn.Linear(1, 1), []
    values = iter([0.3, 0.9, 0.1])  # epochs 2, 5 and the last (6)

    def score():
        epochs_scored.append(len(epochs_scored))
        return next(values)

    cfg = TrainConfig(max_epochs=7, patience=10, warmup_steps=1, eval_every=3)
    r = fit(module=lin, params=lin.parameters(), step_loss=lambda b: (lin(torch.ones(1, 1)) ** 2).sum(),
            epoch_batches=lambda e: [0, 1], score=score, cfg=cfg)
    assert len(epochs_scored) == 3 and r.epochs == 7
    assert [h["val_map50"] for h in r.history] == [None, None, 0.3, None, None, 0.9, 0.1]
    assert r.best_epoch == 5 and r.best_score == 0.9
    cfg.eval_every, values = 7, iter([0.2])  # a fixed-length fit: one score, the last epoch kept
    r = fit(module=lin, params=lin.parameters(), step_loss=lambda b: (lin(torch.ones(1, 1)) ** 2).sum(),
            epoch_batches=lambda e: [0, 1], score=score, cfg=cfg)
    assert r.best_epoch == 6 and [h["val_map50"] for h in r.history].count(None) == 6
