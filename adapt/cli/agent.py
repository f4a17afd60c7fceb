"""CLI of the agent: `rgbx drive`, `rgbx worker`, `rgbx monitor fit|eval`, `rgbx demo`.

Everything that can be checked before the store is touched (models, monitor, drive spec or
source folder) is opened first, so a bad input changes nothing on disk. Progress goes to stderr;
``--json`` prints one object on stdout.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from adapt.cli._common import emit as _emit
from adapt.cli._common import log_line, set_threads, threads_option
from adapt.config import ADAPT_MODES, DEFAULT_SCORE, LABEL_SOURCES, RUNTIMES, AgentConfig

err = Console(stderr=True)
monitor_app = typer.Typer(help="Fit the novelty monitor of a models directory, or compare scores.",
                          no_args_is_help=True)



def _choice(value: str, allowed, what: str) -> str:
    if value not in allowed:
        raise typer.BadParameter(f"{what} must be one of {', '.join(allowed)} (got {value!r})")
    return value


_log = log_line


def _epoch_log(done: int, total: int, info: str) -> None:
    """Training progress as log lines: one per epoch (render/cache steps are too many to print)."""
    if " loss " in info:
        _log(f"  epoch {done}/{total}: {info}")


# ------------------------------------------------------------------------------------- drive
def drive(
    models: Path = typer.Option(..., "--models", help="base models directory (rgbx train base)"),
    agent: Path = typer.Option(..., "--agent", help="agent directory: replay store + bank (created if new)"),
    drive_spec: Optional[Path] = typer.Option(None, "--drive", help="drive spec (JSON/YAML), rendered on the fly"),
    source: Optional[Path] = typer.Option(None, "--source", help="folder of pairs in any dataset format, in frame order"),
    labels: str = typer.Option("gt", "--labels", help="gt | pseudo | import | none: labels for adaptation jobs"),
    adapt: str = typer.Option("inline", "--adapt", help="inline (run jobs here) | worker (enqueue only) | off"),
    trigger_frames: Optional[int] = typer.Option(None, "--trigger-frames", min=1, help="buffered frames that start a job"),
    min_confidence: Optional[float] = typer.Option(None, "--min-confidence", min=0.0, max=1.0,
                                                   help="classifier confidence to use a scene set"),
    unknown_set: Optional[str] = typer.Option(None, "--unknown-set", help="set for frames the monitor calls unknown "
                                              "(default: the fallback set; x-adapter = thermal path only)"),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", min=1, help="stop after this many frames"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    threads: Optional[int] = threads_option(),
    runtime: str = typer.Option("torch", "--runtime", help="torch | onnx: the frame loop's networks on ONNX "
                                "Runtime (rgbx's onnx extra; exported again after every bank change); jobs train on torch"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as one JSON object"),
) -> None:
    """Stream a drive or a folder through the agent: route, flag unknown scenes, buffer, adapt."""
    set_threads(threads)
    from adapt.agent.runtime import Agent
    from adapt.agent.sources import open_source

    _choice(labels, LABEL_SOURCES, "--labels")
    _choice(adapt, ADAPT_MODES, "--adapt")
    _choice(runtime, RUNTIMES, "--runtime")
    if (drive_spec is None) == (source is None):
        raise typer.BadParameter("give exactly one of --drive SPEC or --source ROOT")
    from detector.checkpoint import load_models

    # validate models and source before the agent directory is created
    class_names = load_models(models).class_names
    src = open_source(drive_spec, source, classes=class_names)
    cfg = None
    if agent.exists() and (agent / "store.db").exists():
        from memory.store import Store

        with Store.open(agent, create=False) as st:
            cfg = AgentConfig.saved_in(st)
    cfg = cfg or AgentConfig()
    cfg.job = dataclasses.replace(cfg.job, labels=labels)  # __post_init__ checks it again
    if trigger_frames is not None:
        cfg.trigger_frames = trigger_frames
        cfg.min_frames = min(cfg.min_frames, trigger_frames)
    if min_confidence is not None:
        cfg.min_confidence = min_confidence
    if unknown_set is not None:
        cfg.unknown_set = unknown_set
    ag = Agent(models, agent, cfg, adapt=adapt, device=device, log=_log, runtime=runtime)
    try:
        with Progress(TextColumn("[bold]drive {task.fields[name]}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=err,
                      disable=not err.is_terminal) as bar:
            task = bar.add_task("drive", total=src.total, name=src.name, info="")
            import time

            t0 = time.perf_counter()
            buffered = {"n": 0}

            def on_frame(r) -> None:
                if r.candidate is not None:
                    buffered["n"] = ag.store.candidates.get(r.candidate).count
                n = bar.tasks[0].completed + 1
                fps = n / max(time.perf_counter() - t0, 1e-9)
                bar.update(task, advance=1, info=f"{fps:5.1f} fps  scene {r.scene} ({r.confidence:.2f})  "
                                                 f"{r.state}  set {r.set_name}  buffered {buffered['n']}")

            summary = ag.run(src, on_frame=on_frame, max_frames=max_frames)
    finally:
        ag.close()
    jobs = ", ".join(f"{j['id']}:{j['status']}" for j in summary["jobs"]) or "none"
    text = (f"{summary['frames']} frames in {summary['seconds']:.1f} s ({summary['fps']} fps); "
            f"{summary['flagged']} flagged unknown; candidates {len(summary['candidates'])}; jobs {jobs}\n"
            f"bank: {', '.join(summary['bank'])}\nclassifier scenes: {', '.join(summary['scenes'])}")
    _emit(summary, as_json, text)


# ------------------------------------------------------------------------------------ worker
def worker(
    agent: Path = typer.Argument(..., help="agent directory whose job queue to serve"),
    models: Optional[Path] = typer.Option(None, "--models", help="models directory (default: the one the agent uses)"),
    once: bool = typer.Option(False, "--once", help="exit when the queue is empty"),
    poll: float = typer.Option(2.0, "--poll", help="seconds between queue checks"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    threads: Optional[int] = threads_option(),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Serve an agent's adaptation jobs in this process (the agent keeps driving)."""
    set_threads(threads)
    from adapt.agent.worker import work

    ran = work(agent, models, device, once=once, poll_s=poll, log=_log)
    _emit({"jobs": ran}, as_json, "\n".join(f"job {r['id']}: {r['status']}" for r in ran) or "no jobs")


# ----------------------------------------------------------------------------------- monitor
@monitor_app.command("fit")
def monitor_fit(
    models: Path = typer.Option(..., "--models", help="models directory to add the monitor to"),
    data: Path = typer.Option(..., "--data", help="dataset with train/val splits of the known scenes"),
    score: str = typer.Option(DEFAULT_SCORE, "--score", help="msp | energy | mahalanobis | knn"),
    tpr: float = typer.Option(0.95, "--tpr", help="fraction of known validation frames accepted"),
    device: str = typer.Option("auto", "--device"),
    threads: Optional[int] = threads_option(),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Fit and calibrate the novelty monitor; writes monitor.json and replay.safetensors."""
    set_threads(threads)
    from adapt.novelty.base_fit import fit_base_monitor
    from adapt.novelty.monitor import MonitorConfig
    from detector.checkpoint import load_models
    from detector.model import resolve_device
    from scenarios.readers import open_dataset

    try:
        cfg = MonitorConfig(score=score, tpr=tpr)
    except ValueError as e:
        raise typer.BadParameter(str(e))
    model = load_models(models, resolve_device(device))
    ds = open_dataset(data, classes=model.class_names)
    res = fit_base_monitor(model, models, ds, cfg)
    _emit(res, as_json, f"monitor {res['score']}: threshold {res['threshold']:.4g} "
                        f"(TPR {res['tpr_achieved']:.3f} on {res['val_frames']} validation frames)")


@monitor_app.command("eval")
def monitor_eval(
    models: Path = typer.Option(..., "--models", help="models directory"),
    data: Path = typer.Option(..., "--data", help="dataset holding known and novel scenes"),
    novel: Optional[str] = typer.Option(None, "--novel", help="comma list of novel scenes (default: all unknown)"),
    split: str = typer.Option("test", "--split", help="split of the frames scored"),
    device: str = typer.Option("auto", "--device"),
    threads: Optional[int] = threads_option(),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """AUROC and FPR@95TPR of every novelty score (msp, energy, mahalanobis, knn)."""
    set_threads(threads)
    from adapt.novelty.base_fit import monitor_evidence
    from detector.checkpoint import load_models
    from detector.model import resolve_device
    from scenarios.readers import open_dataset

    model = load_models(models, resolve_device(device))
    ds = open_dataset(data, classes=model.class_names)
    res = monitor_evidence(model, ds, novel.split(",") if novel else None, split)
    lines = [f"known: {', '.join(res['known'])}   ({res['split']} split)", f"{'novel':<10} {'score':<12} auroc  fpr95"]
    for scene, table in list(res["per_scene"].items()) + [("all", res["all"])]:
        for name, m in table.items():
            lines.append(f"{scene:<10} {name:<12} {m['auroc']:.3f}  {m['fpr95']:.3f}")
    _emit(res, as_json, "\n".join(lines))


# -------------------------------------------------------------------------------------- demo
def demo(
    work: Path = typer.Option(Path("rgbx-demo"), "--work", help="folder for the world, models and agent (reused)"),
    plan: str = typer.Option("demo", "--plan", help="demo (CPU default) | tiny (a quick smoke run)"),
    hidden: str = typer.Option("night", "--hidden", help="the scene held out of training and driven into"),
    labels: str = typer.Option("gt", "--labels", help="gt | pseudo: labels of the adaptation job"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    threads: Optional[int] = threads_option(),
    retrain: bool = typer.Option(False, "--retrain", help="train the base stack in --work even when the zoo "
                                 "ships it (about 32 min at demo size on 2 cores)"),
    as_json: bool = typer.Option(False, "--json", help="end with one JSON object on stdout"),
) -> None:
    """The whole loop on the embedded synthetic world: drive into an unseen scene, adapt.

    The base stack comes from the zoo when it ships one (`rgbx zoo list`), else it is trained in --work.
    """
    set_threads(threads)
    from adapt.study.demo import run_demo

    _choice(labels, ("gt", "pseudo"), "--labels")
    res = run_demo(work, plan, hidden, labels, device, log=_log, progress=_epoch_log, retrain=retrain)
    m = res["map50_hidden"]
    job = res["job"] or {}
    text = "\n".join([
        f"held-out scene: {res['hidden']} ({res['test_frames']} test frames, plan {res['plan']}, labels {res['labels']})",
        f"base stack: {'shipped zoo stack ' + res['stack'] if res['stack'] != 'retrained' else 'trained here'} "
        f"({res['models']})",
        f"mAP@0.5 on {res['hidden']}: before {m['before']:.3f} (fallback set 'agnostic'; classifier-routed "
        f"{m['before_adaptive']:.3f}) -> after {m['after']:.3f}" + _gain_text(m.get("gain_paired")),
        f"adaptation job: {job.get('status', 'none')}   bank: {', '.join(res['bank'])}",
        f"on the road (detections logged while driving, unknown frames on '{res['unknown_set']}'): "
        + ", ".join(f"{k} {v['map50']:.3f}" for k, v in res["on_road_map50"].items() if v["map50"] is not None),
        "seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in res["seconds"].items()),
    ])
    _emit(res, as_json, text)


def _gain_text(g: dict | None) -> str:
    from detector.evaluate import format_gain, paired_verdict

    verdict = {"higher": "a gain", "lower": "a loss", "tie": "a tie"}.get(paired_verdict(g))
    return f" (gain {format_gain(g)}, paired 95% interval: {verdict})" if verdict else ""


def agent_bench(
    models: Path = typer.Option(..., "--models", help="base models directory"),
    frames: int = typer.Option(100, "--frames", help="frames streamed for the loop benchmark"),
    job_scene: Optional[str] = typer.Option(None, "--job-scene", help="also time one adaptation job on this scene"),
    job_frames: int = typer.Option(200, "--job-frames", help="buffered frames of that job"),
    module: str = typer.Option("xnorm", "--module", help="xnorm (the demo plan's job: X normalisation and a set, "
                               "refit when accepted) | set (a fusion set alone)"),
    max_batches: str = typer.Option("all", "--max-batches", metavar="N[,N...]",
                                    help="batches per epoch of the job's fits: 'all' or a number; a comma list "
                                         "times one job per value on the same frames and prints each one's time "
                                         "as a ratio to the first's"),
    device: str = typer.Option("auto", "--device"),
    threads: Optional[int] = threads_option(),
    runtime: str = typer.Option("torch", "--runtime", help="torch | onnx: the loop benchmark's networks (bare "
                                "and agent alike) on ONNX Runtime; the job trains on torch either way"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Agent loop frames/s vs bare adaptive inference on the same frames; adaptation job time by step."""
    set_threads(threads)
    from adapt.config import JOB_MODULES
    from adapt.study.agent_bench import bench_job, bench_loop

    if module not in JOB_MODULES:
        raise typer.BadParameter(f"expected one of {', '.join(JOB_MODULES)}, got {module!r}", param_hint="--module")
    _choice(runtime, RUNTIMES, "--runtime")
    caps = _max_batches(max_batches)
    _log(f"agent-bench: loop on {frames} frames ({runtime})")
    res = {"loop": bench_loop(models, frames, device=device, runtime=runtime)}
    if job_scene:
        _log(f"agent-bench: {len(caps)} job(s) on {job_frames} {job_scene} frames (minutes each)")
        jobs = [bench_job(models, job_scene, job_frames, device=device, module=module, refit=module == "xnorm",
                          max_batches=c, log=_log) for c in caps]
        res["job"] = jobs[0]
        if len(jobs) > 1:
            res["jobs"] = jobs
            for j in jobs:
                j["wall_ratio_to_first"] = round(j["wall_seconds"] / jobs[0]["wall_seconds"], 3)
    lp = res["loop"]
    lines = [f"loop ({lp['runtime']}): agent {lp['agent_fps']} fps vs bare adaptive {lp['bare_fps']} fps on "
             f"{lp['frames']} frames: overhead {100 * lp['overhead']:.1f} % of bare predict, "
             f"{100 * lp['overhead_from_frame']:.1f} % of bare predict with the frame's preparation "
             f"(uint8 to float, {lp['prep_ms']:.2f} ms a frame)"]
    for j in res.get("jobs", [res["job"]] if "job" in res else []):
        held = ", ".join(f"{k} {v:.3f}" for k, v in j["map50_held"].items() if v is not None)
        lines.append(f"job ({j['module']}, max batches {j['max_batches'] or 'all'}) on {j['frames']} {j['scene']} "
                     f"frames: {j['status']} in {j['wall_seconds']:.1f} s"
                     + (f" = {j['wall_ratio_to_first']:.2f} x the first" if "wall_ratio_to_first" in j else "")
                     + " (" + ", ".join(f"{k} {v:.1f}" for k, v in j["steps"].items()) + ")"
                     + (f"; held-out mAP@0.5 {held}" if held else ""))
    _emit(res, as_json, "\n".join(lines))


def _max_batches(text: str) -> list[int | None]:
    out = []
    for part in text.split(","):
        part = part.strip()
        if part == "all":
            out.append(None)
        elif part.isdigit() and int(part) >= 1:
            out.append(int(part))
        else:
            raise typer.BadParameter(f"expected 'all' or whole numbers >= 1, comma-separated, got {text!r}",
                                     param_hint="--max-batches")
    return out


def adapt_candidate(
    agent: Path = typer.Argument(..., help="agent directory"),
    candidate: int = typer.Argument(..., help="candidate id (rgbx memory stats / drive --json list them)"),
    labels: str = typer.Option("import", "--labels", help="import (labels from rgbx memory import-labels) | gt | pseudo"),
    run: bool = typer.Option(False, "--run", help="run the job now in this process instead of leaving it to a worker"),
    device: str = typer.Option("auto", "--device"),
    threads: Optional[int] = threads_option(),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Queue an adaptation job for a buffered candidate (e.g. after labelling its exported frames)."""
    from adapt.job.params import JobParams, enqueue
    from memory.store import Store

    _choice(labels, ("import", "gt", "pseudo"), "--labels")
    with Store.open(agent, create=False) as store:
        cand = store.candidates.get(candidate)
        busy = [j.id for j in store.jobs.list() if j.candidate_id == candidate and j.status in ("pending", "running")]
        if busy:
            raise typer.BadParameter(f"candidate {candidate} already has job {busy[0]} {store.jobs.get(busy[0]).status}")
        cfg = AgentConfig.saved_in(store) or AgentConfig()
        jid = enqueue(store, cand.id, JobParams.of(cfg, labels=labels))
    res = {"job": jid, "candidate": candidate, "labels": labels, "status": "pending"}
    if run:
        from adapt.agent.worker import work

        set_threads(threads)

        ran = work(agent, None, device, once=True, log=_log)
        res["status"] = next((r["status"] for r in ran if r["id"] == jid), "pending")
    _emit(res, as_json, f"job {jid} for candidate {candidate} ({labels} labels): {res['status']}")


def register(app: typer.Typer) -> None:
    """Add this part's commands to the `rgbx` app."""
    app.command("drive")(drive)
    app.command("worker")(worker)
    app.add_typer(monitor_app, name="monitor")
    app.command("demo")(demo)
    app.command("agent-bench")(agent_bench)
    app.command("adapt")(adapt_candidate)
