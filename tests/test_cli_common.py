"""Progress off a terminal: plain lines a log file can be read by (one per epoch, one per tenth)."""
from __future__ import annotations

from adapt.cli._common import _Lines, progress_bar


def test_progress_in_a_log_is_a_line_per_epoch_and_per_tenth(capsys):
    with progress_bar("rgb detector") as progress:  # capsys' stderr is no terminal
        assert isinstance(progress, _Lines)
        for e in range(1, 4):
            progress(e, 40, f"rgb loss 0.{e} val map50 0.{e}")
        for i in range(1, 101):
            progress(i, 100, "cache features")
        progress.set_label("x detector")
        progress(1, 40, "x loss 0.9 val map50 0.1")
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln]
    assert [ln for ln in lines if "epoch" in ln] == [f"  rgb detector: epoch {e}/40: rgb loss 0.{e} val map50 0.{e}"
                                                   for e in range(1, 4)] + ["  x detector: epoch 1/40: x loss 0.9 val map50 0.1"]
    steps = [ln.split(" cache")[0].strip() for ln in lines if "cache features" in ln]
    assert steps == [f"rgb detector: {n}/100" for n in (1, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100)], steps
