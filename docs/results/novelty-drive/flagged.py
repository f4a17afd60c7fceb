"""How often each shipped deploy stack's monitor calls a drive's frames unknown, per scene driven:
false alarms on the scenes the stack knows, hits on the one it never saw. One seeded drive of N
frames of one scene each (`rgbx agent-bench`'s drives), the agent with adaptation off and its
default config, on ONNX Runtime; the flagged fraction is frames in the unknown state.

    OMP_NUM_THREADS=1 python docs/results/novelty-drive/flagged.py [--frames 300] [--seed 0] > flagged.md
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from adapt.study.agent_bench import _frames, scratch_agent

STACKS = Path(__file__).resolve().parents[3] / "adapt" / "stacks"
SCENES = ("day", "night", "overcast", "fog", "snow")


def flagged(stack: Path, scene: str, frames: int, seed: int) -> tuple[float, float]:
    """(fraction of frames unknown, median novelty score) of one drive through ``stack``'s agent."""
    with scratch_agent(stack, device="cpu", runtime="onnx") as agent:
        res = [agent.step(s) for s in _frames(scene, frames, agent.model.image_size, seed)]
    return sum(r.state == "unknown" for r in res) / len(res), float(np.median([r.novelty for r in res]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    print(f"Flagged fraction of a {a.frames}-frame drive of each scene (seed {a.seed}); bold: the stack's hidden scene.\n")
    print("| stack | " + " | ".join(SCENES) + " |")
    print("|---" * (len(SCENES) + 1) + "|")
    for hidden in SCENES:
        cells = []
        for scene in SCENES:
            f, med = flagged(STACKS / f"demo-deploy-{hidden}", scene, a.frames, a.seed)
            cell = f"{f:.2f} (median score {med:.0f})"
            cells.append(f"**{cell}**" if scene == hidden else cell)
        print(f"| demo-deploy-{hidden} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
