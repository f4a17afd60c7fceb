"""Deploy protocol, fog hidden from the detectors too: which frame statistics still flag fog?
Validation stills only. Usage: python deploy_fog.py REPORT2 (the `--protocol deploy --hide fog` folder)."""
import sys
import cv2
import numpy as np
import torch
from adapt.novelty.monitor import MahalanobisScore
from adapt.novelty.metrics import evaluate_scores
from detector.checkpoint import load_models
from detector.data import prepare, to_unit
from scenarios.paired import PairedDataset

torch.set_num_threads(1)
model = load_models(sys.argv[1] + "/fog/baseline").eval()
ds = PairedDataset(sys.argv[1] + "/world")


def style(maps, k=2):
    return torch.cat([t for m in maps[:k] for t in (m.mean((2, 3)), m.std((2, 3)))], 1).numpy()


@torch.no_grad()
def feats(idx):
    ps = prepare(ds, idx, model.image_size)
    out = {"rgb-style": [], "x-style": [], "image-stats": []}
    for a in range(0, len(ps), 32):
        rgb, x = to_unit(ps.rgb[a:a + 32]), to_unit(ps.x[a:a + 32])
        r, t = model.inputs(rgb, x)
        out["rgb-style"].append(style(model.backbone("rgb", r)))
        out["x-style"].append(style(model.backbone("x", t)))
        img = rgb.permute(0, 2, 3, 1).numpy()
        lap = [cv2.Laplacian(cv2.cvtColor(i, cv2.COLOR_RGB2GRAY), cv2.CV_32F).var() for i in img]
        out["image-stats"].append(np.c_[img.mean((1, 2)), img.std((1, 2)), np.log(np.asarray(lap) + 1e-6)])
    out = {k: np.concatenate(v) for k, v in out.items()}
    out["rgb+x-style"] = np.c_[out["rgb-style"], out["x-style"]]
    return out, np.array([ds.infos[i].scene for i in idx])


Ftr, ytr = feats(ds.indices(split="train"))
Fva, yva = feats(ds.indices(split="val"))
known = sorted(s for s in set(ytr) if s != "fog")
m = ytr != "fog"
for kind in Ftr:
    sc = MahalanobisScore().fit(features=Ftr[kind][m], labels=np.array([known.index(s) for s in ytr[m]]))
    s = sc.score(features=Fva[kind])
    r = evaluate_scores({"s": s[yva != "fog"]}, {"s": s[yva == "fog"]})["s"]
    print(f"{kind:12s} d={Ftr[kind].shape[1]:4d} fog AUROC {r['auroc']:.3f} FPR95 {r['fpr95']:.3f}", flush=True)

# image statistics need no backbone: every scene held out in turn
for H in sorted(set(ytr)):
    kn = sorted(s for s in set(ytr) if s != H)
    mh = ytr != H
    sc = MahalanobisScore().fit(features=Ftr["image-stats"][mh], labels=np.array([kn.index(s) for s in ytr[mh]]))
    s = sc.score(features=Fva["image-stats"])
    r = evaluate_scores({"s": s[yva != H]}, {"s": s[yva == H]})["s"]
    print(f"image-stats, {H} held out: AUROC {r['auroc']:.3f} FPR95 {r['fpr95']:.3f}", flush=True)
