"""Style statistics (per-channel mean/std) of the RGB backbone maps: novelty on validation."""
import sys
import numpy as np, torch, itertools
from detector.checkpoint import load_models
from detector.data import prepare, to_unit
from scenarios.paired import PairedDataset
from adapt.novelty.monitor import MahalanobisScore
from adapt.novelty.metrics import evaluate_scores
torch.set_num_threads(1)
model = load_models(sys.argv[1] + '/oracle').eval()
ds = PairedDataset(sys.argv[1] + '/world')
@torch.no_grad()
def feats(idx):
    ps = prepare(ds, idx, model.image_size)
    out = []
    for a in range(0, len(ps), 32):
        r, _ = model.inputs(to_unit(ps.rgb[a:a+32]), to_unit(ps.x[a:a+32]))
        rb = model.backbone("rgb", r)
        out.append([torch.cat([m.mean((2, 3)), m.std((2, 3))], 1).numpy() for m in rb])
    return [np.concatenate([o[l] for o in out]) for l in range(len(out[0]))], np.array([ds.infos[i].scene for i in idx])
Ftr, ytr = feats(ds.indices(split="train")); Fva, yva = feats(ds.indices(split="val"))
print([f.shape for f in Ftr], flush=True)
scenes = sorted(set(ytr))
L = len(Ftr)
combos = [c for r in range(1, L + 1) for c in itertools.combinations(range(L), r)]
for combo in combos:
    A = np.concatenate([Ftr[l] for l in combo], 1); B = np.concatenate([Fva[l] for l in combo], 1)
    row = []
    for H in scenes:
        known = [s for s in scenes if s != H]; m = ytr != H
        sc = MahalanobisScore().fit(features=A[m], labels=np.array([known.index(s) for s in ytr[m]]))
        s = sc.score(features=B)
        r = evaluate_scores({"s": s[yva != H]}, {"s": s[yva == H]})["s"]
        row.append(f"{H[:4]} {r['auroc']:.3f}/{r['fpr95']:.2f}")
    print(f"levels {combo} d={A.shape[1]:4d} " + "  ".join(row), flush=True)
