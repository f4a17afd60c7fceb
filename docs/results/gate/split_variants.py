"""How the job's split of its buffer moves the gate's verdict and the test result, on the
deploy-snow LOSO's gt job (its 150 buffered snow frames, cached): each variant trains a set the
way the job's train step does (from agnostic, the demo preset's fusion training, seed 0), then
prints new - rival on the gate's tail (the last 38 frames) and on the 45 snow test stills, with
paired 95 % intervals over 500 bootstrap draws (seed 0).

    python docs/results/gate/split_variants.py REPORT3 job val:8 purged:8 fixed:20:8

job: the set REPORT3's job trained; val:G: early stopping on the tail, G frames dropped before
it (val:0 is the job's split before 720ff03); purged:G: train | G | 22 frames for early stopping | G | tail (the split the
job uses since 720ff03, G = 8); fixed:E:G: E epochs, no early stopping, G frames before the tail.
"""
import json
import re
import sys
import time
from pathlib import Path
import torch
torch.set_num_threads(1)
from detector.checkpoint import load_models, add_set_file
from detector.cache import FeatureCache
from detector.data import prepare
from detector.train_fusion import score_set_on_cache, train_fusion_set
from detector.config import get_preset
from detector.coco import paired_interval
from scenarios.paired import PairedDataset

VARIANT = re.compile(r"^(job|val:\d+|purged:\d+|fixed:[1-9]\d*:\d+)$")
if len(sys.argv) < 3 or not all(VARIANT.match(a) for a in sys.argv[2:]):
    sys.exit(__doc__.strip().split("\n\n")[1].strip())
R, args = Path(sys.argv[1]), sys.argv[2:]
for need in (R / "world", R / "snow/baseline", R / "snow/arm-gt/agent/jobs/1/cache/cache.json"):
    if not need.exists():
        sys.exit(f"{need}: missing (REPORT3 must be a finished deploy-snow LOSO folder)")
model = load_models(R / "snow/baseline", "cpu"); model.eval()
job = R / "snow/arm-gt/agent/jobs/1"
cache = FeatureCache.load(job / "cache")
n = len(cache)
ds = PairedDataset(R / "world", split="test")
idx = [i for i, inf in enumerate(ds.infos) if inf.scene == "snow"]
tc = R / "snow" / "test_cache"  # features of the snow test stills, built once
if not (tc / "cache.json").exists():
    FeatureCache.build(model, prepare(ds, idx, model.image_size)).save(tc)
test = FeatureCache.load(tc)
print("buffer", n, "test stills", len(test), "sets", list(model.sets), flush=True)
B = 500

def compare(name, c, rivals=("agnostic", "x-adapter")):
    v, d = score_set_on_cache(model, name, c, B, 0)
    out = {"new": round(v, 4)}
    for r in rivals:
        rv, rd = score_set_on_cache(model, r, c, B, 0)
        lo, hi = paired_interval(d, rd)
        out[r] = [round(rv, 4), round(v - rv, 4), round(lo, 4), round(hi, 4)]
    return out

k = round(n * 0.25)
for a in args:
    t = time.time()
    name = "cand"
    if name in model.sets:
        model.remove_set(name)
    if a == "job":
        add_set_file(model, job / "set.safetensors", name=name)
        gate = cache.subset(range(n - k, n))
    else:
        kind, *p = a.split(":")
        cfg = get_preset(model.config.preset).fusion_train
        cfg.seed = 0
        if kind == "purged":  # train | gap | val (early stop) | gap | gate
            g = int(p[0]); v = round(n * 0.15)
            gate = cache.subset(range(n - k, n))
            val = cache.subset(range(n - k - g - v, n - k - g))
            train = cache.subset(range(0, n - k - 2 * g - v))
        elif kind == "fixed":  # train | gap | gate, fixed epochs, no early stopping
            e, g = int(p[0]), int(p[1])
            cfg.max_epochs = e; cfg.patience = 10**6
            gate = cache.subset(range(n - k, n)); val = gate
            train = cache.subset(range(0, n - k - g))
        elif kind == "val":  # as the job (early stop on the tail) but the gate tail is purged: sanity
            g = int(p[0])
            gate = cache.subset(range(n - k, n)); val = gate
            train = cache.subset(range(0, n - k - g))
        m = train_fusion_set(model, name, train, val, init_from="agnostic", cfg=cfg)
        print(a, "train", len(train), "val", len(val), "best epoch", m.get("best_epoch"), "epochs", m.get("epochs"), flush=True)
    res = {"variant": a, "gate": compare(name, gate), "test": compare(name, test), "s": round(time.time() - t, 1)}
    print(json.dumps(res), flush=True)
