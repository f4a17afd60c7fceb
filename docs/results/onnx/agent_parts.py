"""Where the agent's own per-frame time goes on ONNX Runtime: one 200-frame agent pass (as
`rgbx agent-bench --runtime onnx` drives it) with the calls it makes timed one by one where the
agent makes them (the shared calls too, to subtract), and the frame row's transaction split into
begin, JSON, insert, reservoir offer and commit. Prints one JSON line:

    OMP_NUM_THREADS=1 python docs/results/onnx/agent_parts.py [--frames N] [--wal-pages] > LOG

``--wal-pages``: also count the WAL pages the last 20 steps' commits write (the checkpoint
thread stopped for that count, so those steps are not timed).
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import json
import shutil
import tempfile
import time
from pathlib import Path

import torch

import adapt.agent.runtime as runtime
from adapt.agent.runtime import Agent
from adapt.config import AgentConfig
from adapt.study.agent_bench import _frames
from memory import frames as frames_mod
from memory import reservoir as reservoir_mod

STACK = Path(__file__).resolve().parents[3] / "adapt" / "stacks" / "demo-deploy-night"
SHARED = ("inputs", "frame", "fused_outputs", "decode", "route")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, default=STACK)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--wal-pages", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp())
    seconds: collections.Counter = collections.Counter()
    try:
        agent = Agent(a.models, tmp / "agent", AgentConfig(), adapt="off", device="cpu", runtime="onnx")
        m, store = agent.model, agent.store
        samples = _frames("day", a.frames + 20, m.image_size, 0)

        def timed(obj, name, key):
            f = getattr(obj, name)

            def g(*args, **kw):
                t0 = time.perf_counter()
                out = f(*args, **kw)
                seconds[key] += time.perf_counter() - t0
                return out
            setattr(obj, name, g)

        for obj, name in ((m, "inputs"), (agent.onnx, "frame"), (agent.onnx, "fused_outputs"), (m, "decode"),
                          (m, "route")):
            timed(obj, name, name)
        for obj, name, key in ((runtime, "prepare_frame", "prepare_frame"), (runtime, "to_unit", "to_unit"),
                               (agent.monitor, "score", "novelty score"), (store, "log_frame", "log_frame"),
                               (agent, "reload", "reload"), (agent, "_buffer", "buffer"),
                               (frames_mod, "dumps", "log_frame: json"), (frames_mod, "insert", "log_frame: insert"),
                               (reservoir_mod, "offer", "log_frame: reservoir offer")):
            timed(obj, name, key)
        write = store._write

        @contextlib.contextmanager
        def split_write(what="write"):  # BEGIN IMMEDIATE, then the block, then COMMIT
            t0 = time.perf_counter()
            with write(what) as c:
                seconds["log_frame: begin"] += time.perf_counter() - t0
                yield c
                t1 = time.perf_counter()
            seconds["log_frame: commit"] += time.perf_counter() - t1
        store._write = split_write
        agent.step(samples[0])
        agent._new_stream()
        seconds.clear()
        t0 = time.perf_counter()
        for s in samples[:a.frames]:
            agent.step(s)
        loop = time.perf_counter() - t0
        timed_s = dict(seconds)  # before the page count's steps add to it
        pages = None
        if a.wal_pages:
            agent._checkpoints.close()
            store.conn.execute("PRAGMA wal_autocheckpoint = 0")
            wal = next(store.root.glob("*-wal"))
            size = int(store.conn.execute("PRAGMA page_size").fetchone()[0]) + 24  # a WAL frame's header
            pages = []
            for s in samples[a.frames:]:
                before = wal.stat().st_size
                agent.step(s)
                pages.append(round((wal.stat().st_size - before) / size, 2))
        agent.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = a.frames
    shared = sum(timed_s[k] for k in SHARED)
    print(json.dumps({"frames": n, "agent_ms": round(1000 * loop / n, 3), "shared_ms": round(1000 * shared / n, 3),
                      "agent_only_ms": round(1000 * (loop - shared) / n, 3),
                      "us_per_frame": {k: round(1e6 * v / n, 1) for k, v in sorted(timed_s.items(), key=lambda kv: -kv[1])},
                      "wal_pages_per_step": pages}))


if __name__ == "__main__":
    main()
