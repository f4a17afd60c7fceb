"""Agent benchmarks (measure, never assert): loop overhead over bare adaptive inference on the
same frames, and the wall time of one adaptation job split by step."""
from __future__ import annotations

import contextlib
import shutil
import tempfile
import time as _time
from pathlib import Path
from typing import Iterator

import torch

from adapt.agent.runtime import Agent
from adapt.config import AgentConfig, JobConfig
from adapt.job.params import JobParams, enqueue
from detector.data import prepare_frame, to_unit
from scenarios.drive import drive_from_segments, iter_drive


def _frames(scene: str, n: int, size: int, seed: int):
    return list(iter_drive(drive_from_segments(f"bench-{scene}", [(scene, n)], seed=seed, size=size)))


@contextlib.contextmanager
def scratch_agent(models: Path, config: AgentConfig | None = None, device: str = "auto", runtime: str = "torch",
                  log=None) -> Iterator[Agent]:
    """An agent of ``models`` with adaptation off, its store in a temporary folder that is removed
    afterwards (benchmarks and studies that drive it by hand)."""
    tmp = Path(tempfile.mkdtemp(prefix="rgbx-bench-"))
    try:
        with Agent(models, tmp / "agent", config or AgentConfig(), adapt="off", device=device, log=log,
                   runtime=runtime) as agent:
            yield agent
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def bench_loop(models: Path, frames: int = 100, scene: str | None = None, seed: int = 0, device: str = "auto",
               runtime: str = "torch") -> dict:
    """Frames/s of the agent loop vs bare adaptive inference (batch 1) on the same frames, both
    on ``runtime`` (torch, or onnx: the networks on ONNX Runtime). The two alternate frame by
    frame on the agent's own networks (its model, or its ONNX Runtime sessions), so both see the
    same load and the same warm weights (docs/results/onnx.md says why); each goes first on every
    other frame, and ``overhead_by_order`` splits the figure by who went first. The bare
    half prepares the raw frame as the agent does (uint8 to float; the drive's frames are at the
    model's size, so no resize), then predicts; ``overhead`` counts only its predict (the
    agent's own preparation is overhead), ``overhead_from_frame`` the preparation too (what a
    detector without the agent pays per frame of this drive). The agent's store checkpoints on
    a thread of its own (memory.checkpointer)."""
    with scratch_agent(models, device=device, runtime=runtime) as agent:
        m = agent.model
        predictor = agent.onnx if agent.onnx is not None else m
        scene = scene or m.scenes[0]
        samples = _frames(scene, frames, m.image_size, seed)
        prep = [0.0]  # seconds preparing the bare half's frames

        def bare(s) -> float:  # seconds in predict; preparing the frame goes to ``prep``
            t0 = _time.perf_counter()
            rgb, x, scale = prepare_frame(s, m.image_size, m.class_names)
            r, t = to_unit(rgb).to(m.device), to_unit(x).to(m.device)
            t1 = _time.perf_counter()
            predictor.predict(r, t, "adaptive", img_scale=torch.as_tensor([1.0 / scale], device=m.device))
            prep[0] += t1 - t0
            return _time.perf_counter() - t1

        def step(s) -> float:
            t0 = _time.perf_counter()
            agent.step(s)
            return _time.perf_counter() - t0

        sums = {"bare_first": [0.0, 0.0], "agent_first": [0.0, 0.0]}  # order -> [bare s, agent s]
        with torch.no_grad():
            bare(samples[0])  # warm-up of each
            agent.step(samples[0])
            agent._new_stream()
            prep[0] = 0.0
            for i, s in enumerate(samples):
                if i % 2 == 0:
                    b = bare(s)
                    sums["bare_first"][0] += b
                    sums["bare_first"][1] += step(s)
                else:
                    a = step(s)
                    sums["agent_first"][0] += bare(s)
                    sums["agent_first"][1] += a
    n = len(samples)
    bare_s, loop = (sum(v[k] for v in sums.values()) for k in (0, 1))
    return {"frames": n, "scene": scene, "runtime": runtime, "bare_fps": round(n / bare_s, 2),
            "agent_fps": round(n / loop, 2), "overhead": round(loop / bare_s - 1.0, 4),
            "overhead_from_frame": round(loop / (bare_s + prep[0]) - 1.0, 4),
            "overhead_by_order": {k: round(a / b - 1.0, 4) if b > 0 else None for k, (b, a) in sums.items()},
            "bare_ms": round(1000 * bare_s / n, 2), "prep_ms": round(1000 * prep[0] / n, 3),
            "agent_ms": round(1000 * loop / n, 2)}


def bench_job(models: Path, scene: str, frames: int = 200, seed: int = 0, device: str = "auto",
              labels: str = "gt", module: str = "xnorm", refit: bool = True, max_batches: int | None = None,
              log=None) -> dict:
    """One adaptation job on ``frames`` buffered frames of ``scene`` (an unseen scene), timed per
    step. Its gate accepts whatever trained (margin -1), so every step runs, the refit too.
    ``log``: the job's own lines (one per step), e.g. to stderr."""
    cfg = AgentConfig(trigger_frames=frames, min_frames=min(60, frames), min_span_s=0.0,
                      job=JobConfig(labels=labels, gate_margin=-1.0, module=module, refit=refit,
                                    max_batches=max_batches))
    with scratch_agent(models, cfg, device=device, log=log) as agent:
        cand = agent.store.candidates.open(0.0, capacity=frames)
        for s in _frames(scene, frames, agent.model.image_size, seed):
            _probs, pooled, _st, set_name, det = agent._infer(s)
            fid = agent.store.log_frame(s.drive, s.frame_index, s.time, None, None, 0.0, True, set_name,
                                        rgb=s.rgb, x=s.x, features={"pooled": pooled},
                                        detections={"boxes": det.boxes, "scores": det.scores, "classes": det.classes},
                                        labels={"boxes": s.boxes, "labels": s.labels})
            agent.store.candidates.add(cand, fid, s.time, pooled)
        agent.store.candidates.close(cand, "queued")
        agent.adapt = "inline"
        jid = enqueue(agent.store, cand, JobParams.of(cfg))  # the agent's own params: both rivals at the gate
        t0 = _time.perf_counter()
        agent.run_job_inline(jid)
        wall = _time.perf_counter() - t0
        job = agent.store.jobs.get(jid)
    m = job.metrics or {}
    return {"frames": frames, "scene": scene, "labels": labels, "module": module, "refit": refit,
            "max_batches": max_batches, "status": job.status, "wall_seconds": round(wall, 2),
            "steps": m.get("seconds", {}), "error": job.error,
            "map50_held": {k: m.get("gate", {}).get(f"map50_{k}") for k in ("new", "fallback", "unknown_set")}}
