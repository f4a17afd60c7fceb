"""Two torch processes on the 2 cores: per-step time of a fixed training workload alone and side
by side, under thread counts and OpenMP wait policies (measures, never asserts).

    python docs/results/threads/share.py [STEPS]      # default 150 steps per process

Workload: the demo preset's X backbone, forward and backward of a batch of 8 at 128 px, SGD step,
seeded. Each configuration starts its processes at once and prints each one's ms/step.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

CONFIGS = [  # name, [(threads, wait policy or None)] per process
    ("alone, 2 threads", [(2, None)]),
    ("alone, 1 thread", [(1, None)]),
    ("alone, 2 threads, passive", [(2, "PASSIVE")]),
    ("pair, 2 + 2 threads", [(2, None), (2, None)]),
    ("pair, 2 + 2 threads, passive", [(2, "PASSIVE"), (2, "PASSIVE")]),
    ("pair, 2 + 1 threads", [(2, None), (1, None)]),
    ("pair, 2 + 1 threads, passive", [(2, "PASSIVE"), (1, "PASSIVE")]),
    ("pair, 1 + 1 threads", [(1, None), (1, None)]),
]

WORK = """
import sys, time, torch
from detector.model import RGBXDetector
torch.manual_seed(0)
m = RGBXDetector.from_preset("demo", ["person", "car"], image_size=128)
m.train()
for p in m.x.parameters():
    p.requires_grad_(True)
opt = torch.optim.SGD(m.x.parameters(), lr=1e-3)
x = torch.rand(8, 3, 128, 128)
n = int(sys.argv[1])
t0 = time.perf_counter()
for _ in range(n):
    loss = sum(o.float().mean() for o in m.x.backbone(x))
    opt.zero_grad(); loss.backward(); opt.step()
print((time.perf_counter() - t0) / n * 1000)
"""


def run(procs: list[tuple[int, str | None]], steps: int) -> list[float]:
    ps = []
    for threads, policy in procs:
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        env.pop("OMP_WAIT_POLICY", None)
        if policy:
            env["OMP_WAIT_POLICY"] = policy
        ps.append(subprocess.Popen([sys.executable, "-c", WORK, str(steps)], env=env, stdout=subprocess.PIPE, text=True))
    return [float(p.communicate()[0].strip()) for p in ps]


def main(steps: int) -> None:
    import platform

    import torch

    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{steps} steps per process, {time.strftime('%Y-%m-%d')}")
    print("| configuration | ms/step per process | vs alone at 2 threads |")
    print("|---|---|---|")
    alone = None
    for name, procs in CONFIGS:
        ms = run(procs, steps)
        alone = alone or ms[0]
        print(f"| {name} | {' / '.join(f'{v:.0f}' for v in ms)} | {' / '.join(f'{alone / v:.2f}x' for v in ms)} |",
              flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 150)
