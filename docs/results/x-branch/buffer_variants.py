"""What part of the frozen stack has to adapt to reach the oracle on a scene the detectors never
saw? On a deploy-protocol LOSO's gt job (its buffered frames, labels and split, read from the
agent folder; nothing there is written), each variant changes one more part of a copy of the
baseline stack and is scored on the hidden scene's test stills, paired with what the job kept.

    python docs/results/x-branch/buffer_variants.py REPORT SCENE [JOB] [--stills]

REPORT: a `rgbx loso --protocol deploy --labels gt` folder (REPORT/world, REPORT/SCENE/baseline,
REPORT/SCENE/arm-gt/agent); JOB: the job id (default 1). The buffer is split as the job split it
(train.json: train | gap | val | gap | gate tail); statistics and training use the train block,
early stopping the val block, and nothing here reads the tail or the test stills before scoring.
With --stills the train and val blocks are replaced by as many of the scene's TRAIN and VAL stills
(independent renders, not one drive's neighbouring frames): the same variants on the data a
fine-tune would want, to tell "this part cannot adapt" from "this buffer cannot teach it".

Variants (each on a fresh copy of the baseline):
  kept            the set the job's gate kept (its bank entry)
  adabn-rgb       BatchNorm statistics of the RGB BiFPN re-estimated on the train block (no labels)
  adabn-rgb-x     ... and of the X backbone and BiFPN
  set             a fusion set trained as the job trains it (from the fallback), base features
  set+head        the same with the fused head trained too (a per-scene head)
  x-ft            the X detector fine-tuned on the train block (the branch's own loss); sets unchanged
  x-ft+sync       ... and the fused head re-copied from the fine-tuned X head
  x-ft+sync+set   ... and a fusion set trained on the new X features (from the fallback)
"""
from __future__ import annotations

import copy
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from detector.cache import FeatureCache
from detector.checkpoint import add_set_file, load_models
from detector.config import TrainConfig, get_preset
from detector.data import make_batch, prepare, prepare_samples
from detector.evaluate import evaluate, format_gain, paired_gain
from detector.train_detector import train_detector
from detector.train_fusion import train_fusion_set
from memory.store import Store
from scenarios.readers import open_dataset
from scenarios.sample import Sample

torch.set_num_threads(1)
args = [a for a in sys.argv[1:] if a != "--stills"]
stills = len(args) < len(sys.argv) - 1
if len(args) not in (2, 3) or (len(args) == 3 and not args[2].isdigit()):
    sys.exit(__doc__.split("\n\n")[1])
report, scene = Path(args[0]), args[1]
job_id = int(args[2]) if len(args) == 3 else 1
base_dir, agent_dir = report / scene / "baseline", report / scene / "arm-gt" / "agent"
job_dir = agent_dir / "jobs" / str(job_id)
for p in (report / "world", base_dir, job_dir / "train.json", job_dir / "labels.json", job_dir / "gate.json"):
    if not p.exists():
        sys.exit(f"{p}: missing (need a finished `rgbx loso --protocol deploy --labels gt` folder)")
results = json.loads((report / "results.json").read_text())
run = results["runs"][scene]
agn, orc = run["map50_hidden"]["agnostic"], run["map50_hidden"]["oracle"]

base = load_models(base_dir, "cpu")
world = open_dataset(report / "world", classes=list(base.class_names))
test = world.indices(scenes={scene}, split="test")
split = json.loads((job_dir / "train.json").read_text())
gate = json.loads((job_dir / "gate.json").read_text())
rows = json.loads((job_dir / "labels.json").read_text())["rows"]
n_tr, g, n_val = split["train_frames"], split["gap_frames"], split["val_frames"]
if not n_val:
    sys.exit(f"job {job_id}: no early-stopping block of its own (val_frames 0); this script needs one")

with Store.open(agent_dir, create=False, readonly=True) as store:
    by_id = {f.id: f for f in store.frames([r["frame"] for r in rows])}

    def prepared(part):
        samples = [Sample(f"frame{r['frame']}", store.get_image(by_id[r["frame"]].rgb),
                          store.get_image(by_id[r["frame"]].x), np.asarray(r["boxes"], np.float32).reshape(-1, 4),
                          np.asarray(r["labels"], np.int64), scene=scene, image_id=r["frame"]) for r in part]
        return prepare_samples(iter(samples), len(samples), base.image_size, base.class_names)

    train_ps, val_ps = prepared(rows[:n_tr]), prepared(rows[n_tr + g: n_tr + g + n_val])
    if stills:
        train_ps = prepare(world, world.indices(scenes={scene}, split="train")[:n_tr], base.image_size)
        val_ps = prepare(world, world.indices(scenes={scene}, split="val")[:n_val], base.image_size)
    kept_name = gate.get("adopted", "trained")
    kept_file = job_dir / ("set.safetensors" if kept_name == "trained" else "adopted.safetensors")
print(f"{scene}: {'stills' if stills else 'buffer'} ({len(rows)} buffered frames); train {len(train_ps)}, val {len(val_ps)} (gap {g}); "
      f"test stills {len(test)}; the job kept {kept_name!r}", flush=True)

fusion_cfg = get_preset(base.config.preset).fusion_train
fallback = base.config.fallback


def bns(module: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    return [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


@torch.no_grad()
def adabn(model, parts: list[nn.Module]) -> None:
    """Replace the running statistics of ``parts`` by their plain average over the train block."""
    model.eval()
    layers = [b for p in parts for b in bns(p)]
    momenta = [b.momentum for b in layers]
    for b in layers:
        b.reset_running_stats()
        b.momentum = None
        b.train()
    for s in range(0, len(train_ps), 8):
        bt = make_batch(train_ps, range(s, min(len(train_ps), s + 8)))
        model.frozen_features(bt.rgb, bt.x)
    for b, mom in zip(layers, momenta):
        b.momentum = mom
    model.eval()


def train_set(model, name: str, head: bool = False) -> None:
    if head:
        model.config.fusion.head = "trained"  # this copy only: lets train_fusion_set move the head
    cfg = copy.deepcopy(fusion_cfg)
    train_fusion_set(model, name, FeatureCache.build(model, train_ps), FeatureCache.build(model, val_ps),
                     init_from=fallback, cfg=cfg, train_head=head)


_x_tuned: dict = {}  # the three x-ft variants share one seeded fine-tune: trained once, then copied


def x_finetune(model) -> None:
    if not _x_tuned:
        cfg = copy.deepcopy(get_preset(model.config.preset).train)
        cfg.max_epochs, cfg.patience, cfg.warmup_steps, cfg.lr = 30, 4, 10, cfg.lr / 2
        r = train_detector(model, "x", train_ps, val_ps, cfg, device="cpu")
        print(f"  x fine-tune: val mAP@0.5 {r['best_map50']:.3f} at epoch {r['best_epoch']} of {r['epochs']}", flush=True)
        _x_tuned.update(copy.deepcopy(model.x.state_dict()))
    model.x.load_state_dict(_x_tuned)


def variant(name: str):
    m = copy.deepcopy(base)
    mode = f"fixed:{fallback}"
    if name == "kept":
        add_set_file(m, kept_file, name="kept")
        mode = "fixed:kept"
    elif name.startswith("adabn"):
        adabn(m, [m.rgb.fpn] + ([m.x.backbone, m.x.fpn] if name == "adabn-rgb-x" else []))
        mode = "x-adapter"  # and the fallback: both printed
    elif name in ("set", "set+head"):
        train_set(m, "new", head=name == "set+head")
        mode = "fixed:new"
    elif name.startswith("x-ft"):
        x_finetune(m)
        if "sync" in name:
            m.sync_head()
        mode = "x-adapter"
        if name.endswith("+set"):
            train_set(m, "new")
            mode = "fixed:new"
    return m, mode


t0 = time.perf_counter()
ref = evaluate(base, world, modes=["x", "x-adapter", fallback], indices=test)
print(f"baseline on {scene} test: x {ref['map50']['x'][scene]:.3f}, x-adapter {ref['map50']['x-adapter'][scene]:.3f}, "
      f"{fallback} {ref['map50'][fallback][scene]:.3f}; LOSO: agnostic {agn:.3f}, oracle {orc:.3f}", flush=True)
names = ["kept", "adabn-rgb", "adabn-rgb-x", "set", "set+head", "x-ft", "x-ft+sync", "x-ft+sync+set"]
print(f"| variant | scored mode | {scene} test mAP@0.5 | minus what the job kept, paired | recovery | x alone | {fallback} |")
print("|---|---|---|---|---|---|---|")
for name in names:
    t = time.perf_counter()
    m, mode = variant(name)
    res = evaluate(m, world, modes=sorted({mode, "x", fallback}), indices=test)
    if name == "kept":  # first: every later variant is paired with it
        kept_eval = res
    v = res["map50"][mode][scene]
    rec = (v - agn) / (orc - agn)
    gain = paired_gain(res, mode, kept_eval, "fixed:kept", scene)
    print(f"| {name} | {mode} | {v:.3f} {res['ci95_map50'][mode][scene]} | {format_gain(gain)} | {rec:.2f} | "
          f"{res['map50']['x'][scene]:.3f} | {res['map50'][fallback][scene]:.3f} |  ({time.perf_counter() - t:.0f} s)",
          flush=True)
print(f"total {time.perf_counter() - t0:.0f} s")
