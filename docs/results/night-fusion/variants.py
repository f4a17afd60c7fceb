"""Can a fusion-set recipe make fused night detection beat the x-adapter control, chosen on
validation? On a trained base stack (its detectors, x-adapter and cached features are reused; the
stack's folder is only read), each variant trains a new `agnostic` set on the stack's cached train
features, and a night set from it (as `rgbx train base` does: the scene set starts as a copy of
agnostic). Every set stops early on the stack's validation cache, as train base does.

    python docs/results/night-fusion/variants.py MODELS WORLD [VARIANT ...]

MODELS: a `rgbx train base` folder with its stages (MODELS/stages/cache_train, cache_val), e.g.
REPORT/oracle of `rgbx loso --plan demo --protocol paper`; WORLD: its dataset (REPORT/world).
Prints, per variant, validation then test mAP@0.5 (all scenes, night) of its agnostic and night
sets next to x-adapter, and the paired test gains over x-adapter with 95 % bootstrap intervals
(200 resamples of the test stills, seed 0, the same resamples for every set). The rule that
picks a variant reads validation only: the largest night validation gain of agnostic over
x-adapter, among variants whose all-scene validation mAP is not below the repro's.

Variants:
  repro        the preset's recipe (what the stack's own agnostic came from)
  from-xad     agnostic starts as a copy of x-adapter with the RGB input switched on and the RGB
               columns of each 1x1 conv zeroed: it begins near the control (only the attention
               masks, which now see RGB, differ), so what it adds must come from RGB
  passthrough  FusionConfig.conv_init = "x-passthrough" (the 1x1 conv starts as the X features)
  lr2          twice the preset's learning rate
  eca          ECA blocks instead of CBAM (the paper's ablation)
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from adapt.study.loso_report import fmt
from detector.bank import AGNOSTIC, X_ADAPTER
from detector.cache import FeatureCache
from detector.checkpoint import load_models
from detector.config import get_preset
from detector.coco import paired_interval, percentile_interval
from detector.data import prepare
from detector.evaluate import format_gain
from detector.train_fusion import score_set_on_cache, train_fusion_set
from scenarios.readers import open_dataset

VARIANTS = ("repro", "from-xad", "passthrough", "lr2", "eca")
SCENE = "night"
DRAWS = 200

torch.set_num_threads(1)
args = sys.argv[1:]
if len(args) < 2 or any(v not in VARIANTS for v in args[2:]):
    sys.exit(__doc__.split("\n\n")[1] + f"\nvariants: {', '.join(VARIANTS)}")
models, world_dir = Path(args[0]), Path(args[1])
stages = models / "stages"
for p in (models / "model.json", stages / "cache_train" / "cache.json", stages / "cache_val" / "cache.json", world_dir):
    if not p.exists():
        sys.exit(f"{p}: missing (need a `rgbx train base` folder with its stages, and its world)")
variants = args[2:] or list(VARIANTS)

base = load_models(models, "cpu")
if X_ADAPTER not in base.sets:
    sys.exit(f"{models}: no x-adapter set in the bank")
train = FeatureCache.load(stages / "cache_train", mmap=False)
val = FeatureCache.load(stages / "cache_val", mmap=False)
world = open_dataset(world_dir, classes=list(base.class_names))
t = time.perf_counter()
test = FeatureCache.build(base, prepare(world, world.indices(split="test"), base.image_size))
print(f"{models}: train {len(train)}, val {len(val)}, test {len(test)} items (test cache {time.perf_counter() - t:.0f} s)",
      flush=True)
parts = {"val": {"all": val, SCENE: val.subset(val.indices({SCENE}))},
         "test": {"all": test, SCENE: test.subset(test.indices({SCENE}))}}
cfg0 = get_preset(base.config.preset).fusion_train


def scores(model, name: str) -> dict:
    """split -> part -> (mAP@0.5, bootstrap draws)."""
    return {sp: {k: score_set_on_cache(model, name, c, draws=DRAWS if sp == "test" else 0) for k, c in d.items()}
            for sp, d in parts.items()}


def gain(a: dict, b: dict, part: str) -> str:
    (va, da), (vb, db) = a["test"][part], b["test"][part]
    return format_gain({"delta": va - vb, "ci95": paired_interval(da, db)})


def ci(s: dict, part: str) -> str:
    v, d = s["test"][part]
    return fmt(v, percentile_interval(d))


control = scores(base, X_ADAPTER)
rows = {}
for v in variants:
    model = load_models(models, "cpu")
    for name in list(model.sets):
        if name != X_ADAPTER:
            model.remove_set(name)
    cfg = dataclasses.replace(cfg0, lr=cfg0.lr * 2) if v == "lr2" else cfg0
    if v == "passthrough":
        model.bank.cfg = dataclasses.replace(model.bank.cfg, conv_init="x-passthrough")
    if v == "eca":
        model.bank.cfg = dataclasses.replace(model.bank.cfg, block="eca")
    if v == "from-xad":
        model.add_set(AGNOSTIC, init_from=X_ADAPTER, zero_rgb=False)
        with torch.no_grad():
            for block in model.bank[AGNOSTIC]:
                block.conv.weight[:, :block.channels] = 0
    t = time.perf_counter()
    m_a = train_fusion_set(model, AGNOSTIC, train, val, cfg=cfg)
    m_n = train_fusion_set(model, SCENE, train.subset(train.indices({SCENE})), parts["val"][SCENE],
                           init_from=AGNOSTIC, cfg=cfg)
    rows[v] = {"agnostic": scores(model, AGNOSTIC), SCENE: scores(model, SCENE),
               "epochs": (m_a["best_epoch"], m_n["best_epoch"]), "seconds": time.perf_counter() - t}
    r = rows[v]
    print(f"{v}: trained in {r['seconds']:.0f} s (best epochs agnostic {r['epochs'][0]}, night {r['epochs'][1]}); "
          f"val all / night: agnostic {r['agnostic']['val']['all'][0]:.3f} / {r['agnostic']['val'][SCENE][0]:.3f}, "
          f"night set - / {r[SCENE]['val'][SCENE][0]:.3f}", flush=True)

print(f"\nx-adapter: val all / night {control['val']['all'][0]:.3f} / {control['val'][SCENE][0]:.3f}; "
      f"test all {ci(control, 'all')}, night {ci(control, SCENE)}")
print("\n| variant | val all: agnostic | val night: agnostic / night set (x-adapter "
      f"{control['val'][SCENE][0]:.3f}) | test all: agnostic | test night: agnostic | test night: night set "
      "| agnostic - x-adapter, test all | agnostic - x-adapter, test night | night set - x-adapter, test night |")
print("|---|---|---|---|---|---|---|---|---|")
for v, r in rows.items():
    a, n = r["agnostic"], r[SCENE]
    print(f"| {v} | {a['val']['all'][0]:.3f} | {a['val'][SCENE][0]:.3f} / {n['val'][SCENE][0]:.3f} | {ci(a, 'all')} | "
          f"{ci(a, SCENE)} | {ci(n, SCENE)} | {gain(a, control, 'all')} | {gain(a, control, SCENE)} | "
          f"{gain(n, control, SCENE)} |")
if "repro" in rows:
    floor = rows["repro"]["agnostic"]["val"]["all"][0]
    ok = [v for v, r in rows.items() if r["agnostic"]["val"]["all"][0] >= floor]
    pick = max(ok, key=lambda v: rows[v]["agnostic"]["val"][SCENE][0] - control["val"][SCENE][0])
    print(f"\npicked on validation (largest night gain over x-adapter, all-scene val >= repro's {floor:.3f}): {pick}")
print(json.dumps({v: {"epochs": r["epochs"], "seconds": round(r["seconds"], 1)} for v, r in rows.items()}))
