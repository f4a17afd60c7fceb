"""Label-free scene statistics (AdaBN) with a FIXED prior: a grid of (branches, alpha, mode) scored
on one hidden scene's stills, to choose one setting on the val stills of every scene and then
score that setting once on the test stills.

Why: the learning curve's `x-adabn` row chooses its alpha and mode on the buffer's validation
block; with pseudo-labels (the X detector's boxes) that block chose alpha 0.1 and the x-adapter
mode, where gt on the same block chose better (docs/results/exposure.md). A prior fixed in
advance needs no labels at all, so nothing in the row is judged with a rival's labels.

    OMP_NUM_THREADS=1 python docs/results/exposure/adabn_grid.py SCENE WORK --split val|test [--only B:A:MODE]

SCENE is hidden (the zoo's demo-deploy-SCENE stack); the buffer is the learning curve's at 600
frames (4 drives, seeds 1000+k of the demo plan, no labels read); its train block gives the
statistics. BRANCHES: "x" (X backbone + BiFPN, the curve's x-adabn), "x+rgb" (the RGB
branch's backbone + BiFPN as well: the RGB detector never saw the scene either) or "x+head"
(the fused head's layers too, their statistics taken on the mode's own fused maps of the buffer
after the X statistics were mixed; effdet's head normalises each level apart). Each setting is
scored with paired intervals (bootstrap seed 0, 200 resamples) against the stack's fallback and
x-adapter on the same stills. Writes WORK/adabn-SCENE-SPLIT.json.
"""
from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import torch

from adapt import zoo
from adapt.envinfo import environment
from adapt.study.exposure import buffered_samples, exposure_blocks, stack_for
from adapt.study.stages import plan_world
from detector.checkpoint import load_models
from detector.data import make_batch, prepare
from detector.evaluate import evaluate, paired_gain
from detector.files import write_json
from detector.model import _bn_of
from detector.train_detector import batch_statistics
from scenarios.loso import get_plan

ALPHAS = (0.1, 0.2, 0.3, 0.5, 0.7, 1.0)
BRANCHES = ("x", "x+rgb", "x+head")


def layers_of(m, branch: str):
    b = getattr(m, branch)
    return _bn_of(b.backbone, b.fpn)


def batches(n: int) -> list[range]:
    """Batches of 16 in order, the last one shorter (the learning curve's x-adabn batching)."""
    return [range(s, min(n, s + 16)) for s in range(0, n, 16)]


def buffer_stats(m, train_ps, branch: str):
    """The buffer's own statistics of ``branch``'s backbone + BiFPN layers (AdaBN, alpha 1)."""
    norm = m.normalize_rgb if branch == "rgb" else m.normalize_x

    def forward(idx) -> None:
        getattr(m, branch).fpn(list(getattr(m, branch).backbone(norm(getattr(make_batch(train_ps, idx), branch)))))

    return batch_statistics(layers_of(m, branch), forward, batches(len(train_ps)))


@torch.no_grad()
def mixed(base, stats: dict, alpha: float):
    """A copy of ``base`` whose layers of each branch in ``stats`` hold (1 - alpha) source + alpha buffer."""
    m = copy.deepcopy(base).eval()
    for branch, buf in stats.items():
        for b, (mu, var) in zip(layers_of(m, branch), buf):
            b.running_mean.mul_(1 - alpha).add_(alpha * mu)
            b.running_var.mul_(1 - alpha).add_(alpha * var)
    return m


@torch.no_grad()
def with_head_stats(m, train_ps, set_name: str, alpha: float):
    """``m`` with its fused head's statistics mixed as the branches' are, taken on the maps
    ``set_name`` fuses from the buffer (``m``'s own, already mixed, branch statistics)."""
    layers = m.head_norm_layers()

    def forward(idx) -> None:
        bt = make_batch(train_ps, idx)
        f = m.frozen_features(bt.rgb, bt.x)
        m.head(m.fuse(f, [set_name] * len(f)))

    for b, (mu, var) in zip(layers, batch_statistics(layers, forward, batches(len(train_ps)))):
        mu0, var0 = b.running_mean.clone(), b.running_var.clone()
        b.running_mean.copy_(mu).mul_(alpha).add_((1 - alpha) * mu0)
        b.running_var.copy_(var).mul_(alpha).add_((1 - alpha) * var0)
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("work", type=Path)
    ap.add_argument("--split", default="val", choices=["val", "test"])
    ap.add_argument("--branches", default=",".join(BRANCHES), help="comma-separated BRANCHES of the grid")
    ap.add_argument("--only", default=None, help="one setting BRANCHES:ALPHA:MODE (the one chosen on val)")
    a = ap.parse_args()
    torch.manual_seed(0)
    plan = get_plan("demo")
    name = stack_for(plan, a.scene, print)
    a.work.mkdir(parents=True, exist_ok=True)
    world = plan_world(plan, a.work / "world")
    base = load_models(zoo.materialize(name, a.work / "stacks" / name), "cpu").eval()
    fallback = base.config.fallback
    modes = ["x-adapter", fallback]
    stills = prepare(world, world.indices(scenes={a.scene}, split=a.split), base.image_size)
    ref = evaluate(base, world, modes=modes, prepared=stills)
    print(f"{a.scene} {a.split} stills {len(stills)}: x-adapter {ref['map50']['x-adapter'][a.scene]:.3f}, "
          f"{fallback} {ref['map50'][fallback][a.scene]:.3f}", flush=True)
    t = time.perf_counter()
    samples, drives = buffered_samples(plan, a.scene, 600, 600)
    train_ps, _ = exposure_blocks(samples, base)  # the validation block is not used: nothing is chosen here
    stats = {br: buffer_stats(base, train_ps, br) for br in ("x", "rgb")}
    print(f"buffer: {drives} drives, {len(train_ps)} train frames, statistics in {time.perf_counter() - t:.0f} s", flush=True)
    grid = [(br, al, md) for br in a.branches.split(",") for al in ALPHAS for md in modes]
    if a.only:
        br, al, md = a.only.split(":")
        grid = [(br, float(al), md)]
    rows = []
    for br, al, md in grid:
        m = mixed(base, {k: stats[k] for k in br.split("+") if k in stats}, al)
        if "head" in br:
            m = with_head_stats(m, train_ps, md, al)
        ev = evaluate(m, world, modes=[md, "x"], prepared=stills)
        row = {"branches": br, "alpha": al, "mode": md, "map50": round(ev["map50"][md][a.scene], 4),
               "x_alone": round(ev["map50"]["x"][a.scene], 4),
               "vs_fallback": paired_gain(ev, md, ref, fallback, a.scene),
               "vs_x_adapter": paired_gain(ev, md, ref, "x-adapter", a.scene)}
        rows.append(row)
        print(f"| {br} | {al} | {md} | {row['map50']:.3f} | {row['vs_fallback']} | {row['vs_x_adapter']} | x {row['x_alone']:.3f} |",
              flush=True)
    out = a.work / f"adabn-{a.scene}-{a.split}{'' if a.branches == ','.join(BRANCHES) else '-' + a.branches}.json"
    write_json(out, {"scene": a.scene, "split": a.split, "stack": name, "buffer_train": len(train_ps),
                     "base": {k: ref["map50"][k][a.scene] for k in modes}, "rows": rows, "env": environment()}, indent=1)
    print(out)


if __name__ == "__main__":
    main()
