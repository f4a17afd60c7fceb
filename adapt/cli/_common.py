"""Helpers every `rgbx` command group shares: one JSON object on stdout with its environment,
progress on stderr that a log file can read too (a bar only draws on a terminal), the torch
thread setting and opening a dataset folder."""
from __future__ import annotations

import json
import os
import sys
import time
from contextlib import contextmanager

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from adapt.envinfo import with_environment

err = Console(stderr=True)
LINES_PER_STEP = 10  # off a terminal: one progress line per tenth of a step (and one per epoch)


def emit(obj, as_json: bool, text: str = "") -> None:
    """``--json``: one object on stdout with the environment it was computed in; else ``text``."""
    if as_json:
        sys.stdout.write(json.dumps(with_environment(obj), default=str) + "\n")
    else:
        typer.echo(text)


# One torch thread per process unless told: two rgbx processes sharing the cores then keep most of
# their speed instead of collapsing to a fraction (docs/results/threads.md).
DEFAULT_THREADS = 1
_told: list[str] = []
_pending: list[str] = []  # said with the command's first progress line: bad input stays one line


def threads_option():
    """The ``--threads`` option every torch command takes."""
    return typer.Option(None, "--threads", min=1, show_default=False,
                        help=f"torch CPU threads (default {DEFAULT_THREADS}, or OMP_NUM_THREADS when set: "
                             "processes sharing the cores keep their speed)")


def set_threads(threads: int | None) -> int:
    """torch's CPU threads for this process: ``--threads``, else OMP_NUM_THREADS (torch read it at
    import), else DEFAULT_THREADS. Says the choice once per process on stderr, before the
    command's first progress line; returns it."""
    import torch

    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if threads:
        torch.set_num_threads(threads)
        why = "--threads"
    elif env:
        why = f"OMP_NUM_THREADS={env}"
    else:
        torch.set_num_threads(DEFAULT_THREADS)
        why = "the default; --threads N for more when nothing else runs"
    n = torch.get_num_threads()
    line = f"torch threads: {n} ({why})"
    if line not in _told:  # once per process, again only if it changes
        _told.append(line)
        _pending.append(line)
    return n


def _say_pending() -> None:
    while _pending:
        err.print(f"[dim]{escape(_pending.pop(0))}[/dim]", highlight=False, soft_wrap=True)


def open_data(data, class_names=None):
    """A dataset folder in any registered format (scenarios.readers), with ``class_names`` if given."""
    from scenarios.readers import open_dataset

    kw = {} if class_names is None else {"classes": list(class_names)}
    return open_dataset(data, **kw)


def log_line(line: str) -> None:
    _say_pending()
    err.print(f"[dim]{escape(line)}[/dim]", highlight=False, soft_wrap=True)  # a log file gets whole lines


class _Lines:
    """``progress(done, total, info)`` as plain stderr lines: every epoch (its info carries the
    loss), else at the first item, each tenth of the total and the last."""

    def __init__(self, label: str):
        self.label, self.step, self.next, self.t0 = label, None, 0, time.perf_counter()

    def __call__(self, done: int, total: int, info: str = "") -> None:
        if " loss " in info:
            log_line(f"  {self.label}: epoch {done}/{total or '?'}: {info}")
            return
        step = (self.label, info.split(" ")[0] if info else "", total)
        if step != self.step:
            self.step, self.next = step, 0
        tenth = LINES_PER_STEP * done // total if total else 0  # integers: 30/100 is not 0.3000...04
        if done == 1 or tenth >= self.next or (total and done >= total):
            self.next = tenth + 1
            of = f"/{total}" if total else ""
            log_line(f"  {self.label}: {done}{of} {info} ({time.perf_counter() - self.t0:.0f} s)".rstrip())

    def set_label(self, text: str) -> None:
        self.label, self.step = text, None


@contextmanager
def progress_bar(label: str):
    """Yields a ``progress(done, total, info)`` callback (with ``set_label``): a rich bar on a
    terminal, plain lines when stderr is a file or a pipe (nohup, a scheduler, CI)."""
    if not err.is_terminal:
        yield _Lines(label)
        return
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=err, transient=False) as bar:
        task = bar.add_task(label, total=None, info="")

        def progress(done: int, total: int, info: str = "") -> None:
            _say_pending()  # with the first step, not before an error refused earlier in the block
            bar.update(task, completed=done, total=total or None, info=info)

        progress.set_label = lambda text: bar.update(task, description=text, completed=0, total=None)  # type: ignore[attr-defined]
        yield progress
