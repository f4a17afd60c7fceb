"""CLI of the replay store: ``rgbx bank``, ``rgbx jobs`` and ``rgbx memory``.

Read commands open the store read-only (SQLite ``mode=ro``) and never create one, so pointing
them at the wrong path changes nothing. ``--json`` prints one JSON object on stdout.
"""
from __future__ import annotations

import datetime as _dt
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from memory.bench import DEFAULT_FRAME_MS, run_bench
from memory.errors import StoreError
from memory.prune import check_policy
from memory.registry import BankRegistry
from memory.store import Store

bank_app = typer.Typer(help="The module bank registry of an agent store.", no_args_is_help=True)
jobs_app = typer.Typer(help="Adaptation jobs of an agent store.", no_args_is_help=True)
memory_app = typer.Typer(help="The replay store: stats, annotation round trip, benchmark.",
                         no_args_is_help=True)

AGENT = typer.Argument(..., help="Agent store directory (holds store.db).")
JSON = typer.Option(False, "--json", help="Print one JSON object on stdout.")
out = Console()
err = Console(stderr=True)


def _open(agent: Path, write: bool = False) -> Store:
    return Store.open(agent, create=False, readonly=not write)


def _write(agent: Path, op: Callable[[Store], Any]) -> Any:
    """``op`` on a scratch copy of the store first, then on the store: a refused write (bad name,
    id or file) leaves the store as it was, schema and folders included."""
    with Store.scratch_copy(agent) as s:
        op(s)
    with _open(agent, write=True) as s:
        return op(s)


def _when(t: float | None) -> str:
    return "" if t is None else _dt.datetime.fromtimestamp(t).strftime("%Y-%m-%d %H:%M:%S")


def _plain(obj: Any) -> Any:
    """Dataclasses (with Paths) as JSON-ready dicts."""
    d = asdict(obj)
    return {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, default=str))


def _short(d: dict, n: int = 60) -> str:
    s = json.dumps(d, default=str) if d else ""
    return s if len(s) <= n else s[: n - 3] + "..."


TIME_FIELDS = ("created", "started", "finished", "heartbeat", "lease_until")


def _rows_table(title: str, columns: tuple[str, ...], rows) -> Table:
    """A list of records as a table with one header row."""
    t = Table(title=title)
    for col in columns:
        t.add_column(col)
    for row in rows:
        t.add_row(*row)
    return t


def _fields_table(title: str, d: dict) -> Table:
    """One record as a two-column table (dicts as indented JSON, times as dates)."""
    t = Table(title=title, show_header=False)
    t.add_column("field")
    t.add_column("value")
    for k, v in d.items():
        t.add_row(k, json.dumps(v, indent=1) if isinstance(v, dict) else
                  (_when(v) if k in TIME_FIELDS else str(v)))
    return t


# ----------------------------------------------------------------------------- bank


@bank_app.command("list")
def bank_list(agent: Path = AGENT, all_: bool = typer.Option(False, "--all",
              help="Include retired and rejected versions."), as_json: bool = JSON) -> None:
    """List the bank's sets (active ones unless --all)."""
    with _open(agent) as s:
        entries = s.bank.list() if all_ else s.bank.active()
        version = s.bank.version()
    if as_json:
        _print_json({"bank_version": version, "sets": [_plain(e) for e in entries]})
        return
    out.print(_rows_table(
        f"bank of {agent} (version {version})",
        ("name", "version", "kind", "scene", "status", "parent", "sha256", "created", "metrics"),
        ((e.name, str(e.version), e.kind, e.scene, e.status, e.parent or "", e.sha256[:12],
          _when(e.created), _short(e.metrics)) for e in entries)))


@bank_app.command("show")
def bank_show(agent: Path = AGENT, name: str = typer.Argument(..., help="Set name."),
              version: Optional[int] = typer.Option(None, help="Version (default: active)."),
              verify: bool = typer.Option(False, help="Re-hash the file."),
              as_json: bool = JSON) -> None:
    """Show one set: file, hash, lineage, metrics (optionally re-hash its file)."""
    with _open(agent) as s:
        e = s.bank.entry(name, version)
    if verify:
        BankRegistry.verify(e)
    d = _plain(e)
    if verify:
        d["verified"] = True
    if as_json:
        _print_json(d)
        return
    out.print(_fields_table(e.ref, d))


@bank_app.command("retire")
def bank_retire(agent: Path = AGENT, name: str = typer.Argument(..., help="Set name."),
                version: Optional[int] = typer.Option(None, help="Version (default: active)."),
                as_json: bool = JSON) -> None:
    """Retire a set (the agent stops using it at its next bank check)."""
    changed, bv = _write(agent, lambda s: (s.bank.set_status(name, version, "retired"), s.bank.version()))
    if as_json:
        _print_json({"retired": [e.ref for e in changed], "bank_version": bv})
    else:
        out.print(f"retired {', '.join(e.ref for e in changed)} (bank version {bv})")


@bank_app.command("rename")
def bank_rename(agent: Path = AGENT, old: str = typer.Argument(..., help="Current name."),
                new: str = typer.Argument(..., help="New name."), as_json: bool = JSON) -> None:
    """Rename a set (all its versions), e.g. new-1 -> fog."""
    n, bv = _write(agent, lambda s: (s.bank.rename(old, new), s.bank.version()))
    if as_json:
        _print_json({"renamed": n, "old": old, "new": new, "bank_version": bv})
    else:
        out.print(f"renamed {old} -> {new} ({n} version(s), bank version {bv})")


# ----------------------------------------------------------------------------- jobs


@jobs_app.command("list")
def jobs_list(agent: Path = AGENT, status: Optional[str] = typer.Option(None,
              help="Only this status."), as_json: bool = JSON) -> None:
    """List adaptation jobs."""
    with _open(agent) as s:
        jobs = s.jobs.list(status)
    if as_json:
        _print_json({"jobs": [_plain(j) for j in jobs]})
        return
    out.print(_rows_table(
        f"jobs of {agent}",
        ("id", "kind", "candidate", "status", "attempts", "owner", "created", "finished", "metrics / error"),
        ((str(j.id), j.kind, "" if j.candidate_id is None else str(j.candidate_id), j.status,
          f"{j.attempts}/{j.max_attempts}", j.owner or "", _when(j.created), _when(j.finished),
          j.error or _short(j.metrics)) for j in jobs)))


@jobs_app.command("show")
def jobs_show(agent: Path = AGENT, job_id: int = typer.Argument(..., help="Job id."),
              as_json: bool = JSON) -> None:
    """Show one job with its parameters, metrics and log lines."""
    with _open(agent) as s:
        j = s.jobs.get(job_id)
        logs = s.jobs.logs(job_id)
    d = _plain(j)
    d["log"] = [{"time": t, "line": line} for t, line in logs]
    if as_json:
        _print_json(d)
        return
    out.print(_fields_table(f"job {j.id} ({j.kind}, {j.status})",
                            {k: v for k, v in d.items() if k != "log"}))
    for tm, line in logs:
        out.print(f"{_when(tm)}  {line}", highlight=False)


@jobs_app.command("retry")
def jobs_retry(agent: Path = AGENT, job_id: int = typer.Argument(..., help="Job id."),
               as_json: bool = JSON) -> None:
    """Put a failed or rejected job back in the queue."""
    j = _write(agent, lambda s: (s.jobs.retry(job_id), s.jobs.get(job_id))[1])
    if as_json:
        _print_json({"id": j.id, "status": j.status})
    else:
        out.print(f"job {j.id} is {j.status} again")


# ----------------------------------------------------------------------------- memory


@memory_app.command("stats")
def memory_stats(agent: Path = AGENT, check: bool = typer.Option(False, "--check",
                 help="Also run PRAGMA integrity_check and re-hash every referenced blob."),
                 as_json: bool = JSON) -> None:
    """Frames, flagged, reservoir fill per scene, candidates, jobs, bank and blob bytes."""
    with _open(agent) as s:
        st = s.stats()
        if check:
            st["integrity"] = s.integrity_check()
            st["blob_problems"] = s.verify_blobs()
    if as_json:
        _print_json(st)
    else:
        t = Table(title=f"store {agent} (schema v{st['schema_version']})", show_header=False)
        t.add_column("what")
        t.add_column("value")
        t.add_row("frames", f"{st['frames']} ({st['flagged']} flagged, {st['labelled']} with "
                            f"ground truth, {st['annotated']} annotated)")
        t.add_row("blobs", f"{st['blobs']} files, {st['blob_bytes'] / 1e6:.2f} MB "
                           f"({st['blob_bytes_per_frame'] / 1e3:.1f} kB per frame)")
        t.add_row("database", f"{st['db_bytes'] / 1e6:.2f} MB")
        for scene, r in st["reservoir"].items():
            t.add_row(f"reservoir {scene}", f"{r['items']}/{r['capacity']} kept of {r['seen']} "
                                            f"seen")
        for c in st["candidates"]:
            span = "" if c["t_first"] is None else f", t {c['t_first']:.1f}-{c['t_last']:.1f}"
            t.add_row(f"candidate {c['id']}", f"{c['status']}: {c['count']}/{c['capacity']} "
                                              f"kept of {c['seen']}{span}")
        t.add_row("jobs", ", ".join(f"{k} {v}" for k, v in st["jobs"].items()))
        t.add_row("bank", ", ".join(f"{k} {v}" for k, v in st["bank"].items()) +
                  f" (version {st['bank_version']})")
        if check:
            t.add_row("integrity", st["integrity"])
            t.add_row("blob problems", "\n".join(st["blob_problems"]) or "none")
        out.print(t)
    if check and (st["integrity"] != "ok" or st["blob_problems"]):
        # SystemExit, not typer.Exit: adapt.cli.main runs click with standalone_mode=False,
        # which turns typer.Exit into a return value that main() drops
        raise SystemExit(1)


@memory_app.command("export-candidate")
def memory_export(agent: Path = AGENT, cand: int = typer.Argument(..., help="Candidate id."),
                  out_dir: Path = typer.Option(..., "--out", help="Output folder (new or empty)."),
                  as_json: bool = JSON) -> None:
    """Write a candidate's frames as a paired-COCO folder for labelling."""
    with _open(agent) as s:
        path = s.candidates.export(cand, out_dir)
    n = len(json.loads((path / "annotations.json").read_text())["images"])
    if as_json:
        _print_json({"out": str(path), "images": n, "candidate": cand})
    else:
        out.print(f"exported {n} frames of candidate {cand} to {path}")


@memory_app.command("import-labels")
def memory_import(agent: Path = AGENT, cand: int = typer.Argument(..., help="Candidate id."),
                  file: Path = typer.Argument(..., help="Labelled COCO json."),
                  as_json: bool = JSON) -> None:
    """Attach a labelled COCO json (from export-candidate) to the candidate's frames."""
    if not file.is_file():  # before the store is opened for writing
        raise StoreError(f"{file}: no such file" if not file.exists() else f"{file}: not a file")
    n = _write(agent, lambda s: s.candidates.import_labels(cand, file))
    if as_json:
        _print_json({"imported": n, "candidate": cand})
    else:
        out.print(f"imported labels for {n} frames of candidate {cand}")


@memory_app.command("prune")
def memory_prune(agent: Path = AGENT,
                 keep_last: Optional[int] = typer.Option(None, "--keep-last", help="Keep the newest N frames."),
                 older_than_days: Optional[float] = typer.Option(
                     None, "--older-than-days", help="Drop only frames logged more than this many days ago."),
                 dry_run: bool = typer.Option(False, "--dry-run", help="Count what would go; change nothing."),
                 as_json: bool = JSON) -> None:
    """Bound the store's disk: drop old frames that neither the reservoir nor a candidate keeps,
    the image/feature blobs only they named, and blob files no row names (crash leftovers).
    Without --keep-last/--older-than-days only the leftovers go."""
    older = None if older_than_days is None else older_than_days * 86400.0
    check_policy(keep_last, older)  # before opening
    if dry_run:  # counted on a scratch copy: works on read-only media and never migrates
        with Store.scratch_copy(agent) as s:
            r = s.prune(keep_last, older, dry_run=True)
    else:
        with _open(agent, write=True) as s:
            r = s.prune(keep_last, older, dry_run=False)
    if as_json:
        _print_json(r)
    else:
        verb = "would drop" if dry_run else "dropped"
        out.print(f"{verb} {r['frames_dropped']} frames, {r['blobs_dropped']} blobs and {r['unnamed_files']} "
                  f"unnamed blob files: {r['bytes_freed'] / 1e6:.2f} MB")


@memory_app.command("bench")
def memory_bench(frames: int = typer.Option(200, help="Frames to log."),
                 size: int = typer.Option(256, help="Image side in pixels."),
                 frame_ms: float = typer.Option(DEFAULT_FRAME_MS, help=(
                     "Inference time per frame in ms to compare against (default is an "
                     "assumption, 10 frames/s: pass the detector's measured figure).")),
                 feature_dim: int = typer.Option(576, help="Pooled feature length."),
                 fsync: bool = typer.Option(True, help="fsync blob files (power-loss safety)."),
                 paced: int = typer.Option(50, help="Frames for the background-logger run, "
                                                    "paced at --frame-ms by sleeping."),
                 as_json: bool = JSON) -> None:
    """Frames/s logged with images and features, blob bytes per frame, store vs inference time.

    The goal is store time <= 5 % of inference time per frame; --frame-ms defaults to an
    assumed 100 ms, pass the detector's measured figure."""
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=err, transient=True) as bar:
        task = bar.add_task("logging", total=frames * 2 + min(frames, paced))
        done = {"full": 0, "meta": frames, "background": 2 * frames}
        r = run_bench(frames, size, frame_ms, feature_dim, fsync=fsync, paced_frames=paced,
                      progress=lambda i, n, label: bar.update(
                          task, completed=done[label] + i, description=f"logging ({label})"))
    if as_json:
        _print_json(r)
        return
    t = Table(title=f"store bench: {frames} frames at {size}x{size}, fsync {'on' if fsync else 'off'}",
              show_header=False)
    t.add_column("what")
    t.add_column("value")
    t.add_row("frames/s (images + features)", f"{r['frames_per_s']:.1f}")
    t.add_row("ms per frame (mean / p95)", f"{r['ms_per_frame']:.2f} / {r['ms_per_frame_p95']:.2f}")
    t.add_row("ms per frame, metadata only", f"{r['ms_per_frame_meta_only']:.2f}")
    t.add_row("ms per frame the loop waits, background logger",
              f"{r['ms_per_frame_background_submit']:.2f} ({r['background_paced_frames']} frames "
              f"paced at {frame_ms:g} ms)")
    t.add_row("blob bytes per frame", f"{r['blob_bytes_per_frame']:,}")
    t.add_row("database bytes per frame", f"{r['db_bytes_per_frame']:,}")
    t.add_row("inference ms per frame", f"{frame_ms:g}" + (" (assumed default)"
                                                          if r["frame_ms_assumed"] else ""))
    t.add_row("store / inference", f"{r['ratio_to_inference'] * 100:.1f} % with images, "
                                   f"{r['ratio_to_inference_meta_only'] * 100:.2f} % metadata "
                                   f"only, {r['ratio_to_inference_background'] * 100:.1f} % "
                                   f"background (goal <= {r['goal_ratio'] * 100:.0f} %)")
    out.print(t)


def register(app: typer.Typer) -> None:
    """Add ``bank``, ``jobs`` and ``memory`` to the ``rgbx`` app."""
    app.add_typer(bank_app, name="bank")
    app.add_typer(jobs_app, name="jobs")
    app.add_typer(memory_app, name="memory")
