"""Progress off a terminal: plain lines a log file can be read by (one per epoch, one per tenth);
the thread default every torch command shares."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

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


@pytest.mark.parametrize("arg, env, expect", [
    (None, None, "torch threads: 1 (the default"),
    (2, None, "torch threads: 2 (--threads)"),
    (None, "2", "torch threads: 2 (OMP_NUM_THREADS=2)"),
])
def test_thread_default_is_one_and_said_once(arg, env, expect):
    """One torch thread per process unless --threads or OMP_NUM_THREADS says otherwise (two
    processes sharing the cores then keep their speed), said once on stderr with the first
    progress line (so bad input, refused before any, stays one line)."""
    e = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}  # conftest sets both
    if env:
        e["OMP_NUM_THREADS"] = env
    code = ("import torch; from adapt.cli._common import log_line, set_threads; "
            f"n = set_threads({arg!r}); set_threads({arg!r}); log_line('step'); log_line('step'); "
            "print(n, torch.get_num_threads())")
    r = subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    n = int(expect.split(": ")[1].split(" ")[0])
    assert r.stdout.split() == [str(n), str(n)]
    said = [ln for ln in r.stderr.splitlines() if "torch threads" in ln]
    assert len(said) == 1 and said[0].startswith(expect), r.stderr
    assert r.stderr.splitlines().index(said[0]) == 0  # with the first progress line, not before an error
