"""Two torch processes on the 2 cores: per-step time of a fixed workload alone and side by side,
under thread counts and OpenMP wait policies (measures, never asserts).

    python docs/results/threads/share.py [STEPS] [--defaults]

Workload "train": the demo preset's X backbone, forward and backward of a batch of 8 at 128 px,
SGD step, seeded. Workload "infer": the shipped demo-deploy-night stack's adaptive prediction of
one frame at 128 px (the agent's load). Run from the repository root. Each configuration starts its processes at once and prints each one's
ms/step. ``--defaults`` runs only the before/after pair of rgbx's thread default: torch's own
(before) and rgbx's set_threads(None) (after), alone and two side by side, both workloads.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

CONFIGS = [  # name, [(threads, wait policy or None)] per process; threads "torch": torch's default, "rgbx": rgbx's
    ("alone, 2 threads", [(2, None)]),
    ("alone, 1 thread", [(1, None)]),
    ("alone, 2 threads, passive", [(2, "PASSIVE")]),
    ("pair, 2 + 2 threads", [(2, None), (2, None)]),
    ("pair, 2 + 2 threads, passive", [(2, "PASSIVE"), (2, "PASSIVE")]),
    ("pair, 2 + 1 threads", [(2, None), (1, None)]),
    ("pair, 2 + 1 threads, passive", [(2, "PASSIVE"), (1, "PASSIVE")]),
    ("pair, 1 + 1 threads", [(1, None), (1, None)]),
]
DEFAULTS = [
    ("alone, torch default (before)", [("torch", None)]),
    ("alone, rgbx default (after)", [("rgbx", None)]),
    ("pair, torch default (before)", [("torch", None), ("torch", None)]),
    ("pair, rgbx default (after)", [("rgbx", None), ("rgbx", None)]),
]

WORK = """
import sys, time, torch
from detector.model import RGBXDetector
if sys.argv[3] == "rgbx":
    from adapt.cli._common import set_threads
    set_threads(None)
torch.manual_seed(0)
m = RGBXDetector.from_preset("demo", ["person", "car"], image_size=128)
n = int(sys.argv[1])
if sys.argv[2] == "train":
    m.train()
    for p in m.x.parameters():
        p.requires_grad_(True)
    opt = torch.optim.SGD(m.x.parameters(), lr=1e-3)
    x = torch.rand(8, 3, 128, 128)
    def step():
        loss = sum(o.float().mean() for o in m.x.backbone(x))
        opt.zero_grad(); loss.backward(); opt.step()
else:
    from detector.checkpoint import load_models
    m = load_models("adapt/stacks/demo-deploy-night", "cpu").eval()  # the shipped stack: sets and classifier
    rgb, x = torch.rand(1, 3, 128, 128), torch.rand(1, 1, 128, 128)
    def step():
        with torch.no_grad():
            m.predict(rgb, x, mode="adaptive")
step()
t0 = time.perf_counter()
for _ in range(n):
    step()
print((time.perf_counter() - t0) / n * 1000)
"""


def run(procs: list[tuple[int | str, str | None]], steps: int, work: str = "train") -> list[float]:
    ps = []
    for threads, policy in procs:
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
        if isinstance(threads, int):
            env["OMP_NUM_THREADS"] = str(threads)
        if policy:
            env["OMP_WAIT_POLICY"] = policy
        ps.append(subprocess.Popen([sys.executable, "-c", WORK, str(steps), work, str(threads)], env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs = [p.communicate() for p in ps]
    for p, (_, err) in zip(ps, outs):
        if p.returncode:
            sys.exit(f"workload {work} failed:\n{err}")
    return [float(out.strip()) for out, _ in outs]


def table(configs, steps: int, work: str, base: str) -> None:
    print(f"| {work}: configuration | ms/step per process | vs {base} |")
    print("|---|---|---|")
    alone: dict = {}
    for name, procs in configs:
        ms = run(procs, steps, work)
        if len(procs) == 1:
            alone[procs[0]] = ms[0]
        ref = [alone.get(p, ms[0]) for p in procs] if base == "its own alone" else [alone.get(configs[0][1][0])] * len(ms)
        print(f"| {name} | {' / '.join(f'{v:.1f}' for v in ms)} | {' / '.join(f'{r / v:.2f}x' for r, v in zip(ref, ms))} |",
              flush=True)


def main(steps: int, defaults: bool) -> None:
    import platform

    import torch

    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{steps} steps per process, {time.strftime('%Y-%m-%d')}")
    if defaults:
        for work in ("train", "infer"):
            table(DEFAULTS, steps if work == "train" else steps * 4, work, "its own alone")
    else:
        table(CONFIGS, steps, "train", "alone at 2 threads")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--defaults"]
    main(int(args[0]) if args else 150, "--defaults" in sys.argv[1:])
