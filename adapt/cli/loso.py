"""CLI of the leave-one-scene-out study: `rgbx loso`.

Plan, hidden scenes, label arms and protocol are checked before anything is written; progress
and stage lines go to stderr, ``--json`` prints results.json's object on stdout.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from adapt.cli._common import emit, log_line, progress_bar, set_threads, threads_option
from adapt.study.exposure_variants import VARIANTS

err = Console(stderr=True)
DEVICES = ("auto", "cpu", "cuda")


_log = log_line


def loso(
    plan: str = typer.Option("tiny", "--plan", help="tiny (test-suite size) | demo (the committed full run)"),
    hide: str = typer.Option("all", "--hide", help="hidden scene, comma list, or 'all' (one study per scene)"),
    labels: str = typer.Option("gt", "--labels", help="gt | pseudo | both: label arms of the adaptation job"),
    protocol: str = typer.Option(None, "--protocol", help="deploy | paper (default: the plan's)", show_default=False),
    out: Path = typer.Option(..., "--out", help="report folder (reused: finished stages are skipped)"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    threads: Optional[int] = threads_option(),
    as_json: bool = typer.Option(False, "--json", help="print results.json's object on stdout"),
    only: str = typer.Option(None, "--only", show_default=False,
                             help="world | oracle | baselines: run that part and stop; the whole command "
                                  "then finds it cached. On 2 cores: --only world, then --only oracle and "
                                  "--only baselines (deploy protocol) in two processes at once"),
    retrain: bool = typer.Option(False, "--retrain", help="train the oracle and deploy baselines even when the zoo "
                                 "ships this plan's stacks (a fresh --out takes them from the zoo)"),
    exposure: str = typer.Option(None, "--exposure", show_default=False,
                                 help="the learning curve instead of the study: frames seen in the hidden scene, "
                                      "e.g. 150,600,2400 (--plan demo --protocol deploy --hide SCENE, from the zoo's "
                                      "stack, on the CPU; writes exposure-SCENE.json, curve-SCENE.png, table-SCENE.md; "
                                      "a rerun keeps finished rows; --labels gt|pseudo|mean-teacher|both (or a comma list) picks the "
                                      "label arms; "
                                      "--only and --retrain do not apply)"),
    variants: str = typer.Option("set,x-adabn+set,x-bn+set,bn+set", "--variants",
                                 help="with --exposure: module variants, comma list, of " + ", ".join(VARIANTS)
                                 + " ('job': the product's adaptation job on the buffer, then the adapted bank "
                                 "scored on every scene's stills, known scenes and classifier too)"),
    buffer: int = typer.Option(600, "--buffer", min=10, max=100_000, help="with --exposure: buffered frames at most"),
    split: str = typer.Option("test", "--split", help="with --exposure: stills scored, test | val (val to choose)"),
) -> None:
    """Leave-one-scene-out: train without a scene, drive into it, adapt, and report before/after/oracle.

    With --exposure: the learning curve of the hidden scene (how many frames before a module pays)."""
    set_threads(threads)
    from adapt.study.loso import resolve_hidden, resolve_labels, resolve_protocol, run_loso
    from adapt.study.loso_report import recovery_null_of
    from scenarios.errors import DataError
    from scenarios.loso import get_plan

    if device not in DEVICES:
        raise DataError(f"--device {device!r} unknown (choose from {', '.join(DEVICES)})")
    p = resolve_protocol(get_plan(plan), protocol)
    hidden = resolve_hidden(p, hide)
    if exposure is not None:
        from adapt.study.exposure import resolve_exposure_labels

        arms = resolve_exposure_labels(labels)
    else:
        arms = resolve_labels(labels)
    if out.exists() and not out.is_dir():
        raise DataError(f"--out {out}: exists and is not a folder")
    if exposure is not None:
        _exposure(p, hidden, out, exposure, variants, buffer, split, as_json, tuple(arms))
        return
    with progress_bar("loso") as progress:
        res = run_loso(p, hidden, arms, out, device=device, log=_log, progress=progress, only=only,
                       use_zoo=not retrain)
    if only is not None:
        done = ", ".join(f"{k} {v:.0f} s" for k, v in res["seconds"].items())
        emit(res, as_json, f"--only {only} done in {out} ({done}); the same command without --only finishes the study")
        return
    if as_json:
        from adapt.study.loso import public

        emit(public(res), True)
        return
    lines = [f"LOSO plan {p.name}, {p.protocol} protocol; report: {out / 'report.md'}"]
    for h, r in res["runs"].items():
        m, a = r["map50_hidden"], r["map50_all"]
        rec = f"n/a: {recovery_null_of(r).replace('_', ' ')}" if r["recovery"] is None else f"{r['recovery']:.2f}"
        lines.append(f"{h}: novelty AUROC {r['novelty']['auroc']:.3f} FPR95 {r['novelty']['fpr95']:.3f}; "
                     f"mAP@0.5 on {h} agnostic {m['agnostic']:.3f} adaptive {m['adaptive']:.3f} -> after "
                     f"{_f(m['after'])} (oracle {m['oracle']:.3f}, recovery {rec}); all scenes {a['adaptive']:.3f} -> "
                     f"{_f(a['after'])}; job {r['job_status']}")
    typer.echo("\n".join(lines))


def _exposure(p, hidden: list[str], out: Path, exposure: str, variants: str, buffer: int, split: str,
              as_json: bool, arms: tuple[str, ...] = ("gt",)) -> None:
    """`loso --exposure`: checks first, then one curve per hidden scene."""
    from adapt.study.exposure import check_labels, check_variants, run_exposure, stack_for
    from scenarios.errors import DataError

    if p.protocol != "deploy":
        raise DataError("--exposure needs --protocol deploy (the stack never saw the scene)")
    try:
        points = [int(v) for v in exposure.split(",")]
    except ValueError:
        raise DataError(f"--exposure: whole numbers of frames, comma separated, got {exposure[:80]!r}") from None
    if not points or any(not 1 <= n <= 100_000 for n in points):
        raise DataError(f"--exposure: each point must be 1..100000 frames, got {exposure[:80]!r}")
    if split not in ("test", "val"):
        raise DataError(f"--split must be test or val, got {split[:40]!r}")
    names = check_variants([v for v in variants.split(",") if v])
    check_labels(arms, names)
    for scene in hidden:  # every stack before the first curve starts
        stack_for(p, scene)
    runs = {}
    with progress_bar("exposure") as progress:
        for scene in hidden:
            runs[scene] = run_exposure(p, scene, out, points, names, buffer, split, log=_log, progress=progress,
                                       labels=arms)
    if as_json:
        emit(runs, True)
        return
    for scene in hidden:
        typer.echo(f"{scene}: {out / f'table-{scene}.md'}, {out / f'curve-{scene}.png'}")


def _f(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def register(app: typer.Typer) -> None:
    """Add `rgbx loso` to the app."""
    app.command("loso")(loso)
