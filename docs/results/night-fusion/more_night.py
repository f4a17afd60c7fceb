"""Is night fusion held back by its 210 training frames? On a trained base stack (read only), a
night fusion set and its x-adapter control are trained on the same, larger set of night stills from
an independent render, and scored on that render's night test stills (five times as many as the
stack's world has), paired.

    rgbx render --scenes night --per-scene 1500 --size 128 --seed 7 --splits 0.7,0.15,0.15 --out NIGHT
    python docs/results/night-fusion/more_night.py MODELS WORLD NIGHT

MODELS: a `rgbx train base` folder (e.g. REPORT/oracle of `rgbx loso --plan demo --protocol paper`);
WORLD: its dataset; NIGHT: the independent render (its train / val / test splits; use a seed other
than WORLD's). Both new sets use the preset's fusion recipe and stop early on NIGHT's val split:
  night-more   a copy of the stack's agnostic, trained on NIGHT's train split (as train base trains a
           scene set, with more frames)
  xad-more     a copy of the stack's x-adapter (RGB input still zeroed), trained on the same frames
The stack's own agnostic, night set and x-adapter are scored beside them, on NIGHT's test split
and on WORLD's night test stills.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

from adapt.study.loso_report import fmt
from detector.bank import AGNOSTIC, X_ADAPTER
from detector.cache import FeatureCache
from detector.checkpoint import load_models
from detector.coco import paired_interval, percentile_interval
from detector.config import get_preset
from detector.data import prepare
from detector.evaluate import format_gain
from detector.train_fusion import score_set_on_cache, train_fusion_set
from scenarios.readers import open_dataset

SCENE = "night"
DRAWS = 200

torch.set_num_threads(1)
if len(sys.argv) != 4:
    sys.exit(__doc__.split("\n\n")[1])
models, world_dir, night_dir = map(Path, sys.argv[1:])
for p in (models / "model.json", world_dir, night_dir):
    if not p.exists():
        sys.exit(f"{p}: missing")
model = load_models(models, "cpu")
if SCENE not in model.sets or X_ADAPTER not in model.sets:
    sys.exit(f"{models}: needs a {SCENE!r} set and x-adapter in its bank")
world = open_dataset(world_dir, classes=list(model.class_names))
night = open_dataset(night_dir, classes=list(model.class_names))


def cache(ds, split: str) -> FeatureCache:
    idx = ds.indices(scenes={SCENE}, split=split)
    if not idx:
        sys.exit(f"no {SCENE} frames in the {split} split")
    return FeatureCache.build(model, prepare(ds, idx, model.image_size))


t = time.perf_counter()
tr, va, te, te_world = cache(night, "train"), cache(night, "val"), cache(night, "test"), cache(world, "test")
print(f"{SCENE}: train {len(tr)}, val {len(va)}, test {len(te)} from {night_dir}; {len(te_world)} test stills of "
      f"{world_dir} (caches {time.perf_counter() - t:.0f} s)", flush=True)
cfg = get_preset(model.config.preset).fusion_train
for name, init in (("night-more", AGNOSTIC), ("xad-more", X_ADAPTER)):
    t = time.perf_counter()
    m = train_fusion_set(model, name, tr, va, init_from=init, cfg=cfg)
    print(f"{name}: from {init}, best epoch {m['best_epoch']} of {m['epochs']}, val {m['best_map50']:.3f}, "
          f"{time.perf_counter() - t:.0f} s", flush=True)

sets = (X_ADAPTER, AGNOSTIC, SCENE, "xad-more", "night-more")
scores = {(s, k): score_set_on_cache(model, s, c, draws=DRAWS) for s in sets for k, c in (("new", te), ("world", te_world))}


def ci(s: str, k: str) -> str:
    v, d = scores[(s, k)]
    return fmt(v, percentile_interval(d))


def gain(a: str, b: str, k: str) -> str:
    (va_, da), (vb, db) = scores[(a, k)], scores[(b, k)]
    return format_gain({"delta": va_ - vb, "ci95": paired_interval(da, db)})


print(f"\n| set | night test, {len(te)} new stills | night test, {len(te_world)} stills of the stack's world |")
print("|---|---|---|")
for s in sets:
    print(f"| {s} | {ci(s, 'new')} | {ci(s, 'world')} |")
for a, b in (("night-more", "xad-more"), ("night-more", SCENE), ("xad-more", X_ADAPTER), (AGNOSTIC, X_ADAPTER), (SCENE, X_ADAPTER)):
    print(f"| {a} - {b}, paired | {gain(a, b, 'new')} | {gain(a, b, 'world')} |")
