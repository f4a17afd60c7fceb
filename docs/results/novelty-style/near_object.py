"""Which part of the frame vector makes a near object look novel? Scores the frames 100-110 of
a known segment that an agent kept (flagged or over the threshold) with the base monitor, and the
scene's validation stills, after replacing one column group by the stills' mean. Used on the
paper-protocol day LOSO (overcast frames, a parked car filling the frame). Agents since 39e2803 /
e94c35d keep an over-threshold frame's images only once its stretch turns unknown, so on their
stores this finds only such frames; the figures in novelty-style.md came from a store of before:

    python docs/results/novelty-style/near_object.py REPORT/day/baseline REPORT/world REPORT/day/arm-gt/agent
"""
import sys

import numpy as np
import torch

from adapt.novelty.monitor import NoveltyMonitor
from detector.checkpoint import load_models
from detector.data import prepare_samples, to_unit
from memory.store import Store
from scenarios.paired import PairedDataset
from scenarios.sample import Sample

models, world, agent = sys.argv[1:4]
model = load_models(models, device="cpu").eval()
mon = NoveltyMonitor.load(models, "monitor")
ds = PairedDataset(world)

@torch.no_grad()
def vec(samples):
    ps = prepare_samples(samples, len(samples), model.image_size, model.class_names)
    r, t = model.inputs(to_unit(ps.rgb), to_unit(ps.x))
    rb = model.backbone("rgb", r)
    pooled = model.pool(rb, r)
    return model.classifier(pooled).numpy(), pooled.numpy()

val = [ds[i] for i in ds.indices({"overcast"}, "val")]
lv, fv = vec(val)
with Store.open(agent, create=False, readonly=True) as st:
    frs = [f for f in st.frames() if f.frame_index is not None and 100 <= f.frame_index <= 110 and f.rgb]
    samples = [Sample(f"f{f.frame_index}", st.get_image(f.rgb), st.get_image(f.x), np.zeros((0, 4), np.float32), np.zeros(0, np.int64), scene="overcast") for f in frs]
ld, fd = vec(samples)
sc, ic = model.style_columns, model.image_columns
print("columns style", sc, "image", ic, "dim", fd.shape[1])
groups = {"full": None, "last map -> val mean": (0, sc[0]), "style -> val mean": sc, "image -> val mean": ic}
print("threshold", mon.threshold_)
for name, g in groups.items():
    x = fd.copy()
    if g is not None:
        x[:, g[0]:g[1]] = fv[:, g[0]:g[1]].mean(0)
    s = mon.score(logits=ld, features=x)
    sv = mon.score(logits=lv, features=fv)
    print(f"{name:24s} drive close-car frames: median {np.median(s):8.1f} max {s.max():8.1f} | val overcast median {np.median(sv):6.1f} p99 {np.percentile(sv,99):6.1f}")
# image stats of those frames vs val, in val std units
z = (fd[:, ic[0]:ic[1]] - fv[:, ic[0]:ic[1]].mean(0)) / fv[:, ic[0]:ic[1]].std(0)
print("image-stat z (mean over frames):", np.round(z.mean(0), 2))
