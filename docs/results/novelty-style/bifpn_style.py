"""Which pooled features make hidden scenes novel? Validation split only (oracle caches; paper
protocol: the baseline's detectors are the oracle's, so its features are the same)."""
import numpy as np, sys
from detector.cache import FeatureCache
from adapt.novelty.monitor import MahalanobisScore, KNNScore
from adapt.novelty.metrics import evaluate_scores

tr = FeatureCache.load(sys.argv[1] + '/oracle/stages/cache_train', mmap=False)
va = FeatureCache.load(sys.argv[1] + '/oracle/stages/cache_val', mmap=False)

def feats(c, kind):
    out = []
    levels = range(3) if "low" in kind else range(5)
    for mod in ("rgb", "x"):
        if mod not in kind: continue
        for l in levels:
            a = c.data[f"{mod}_{l}"].astype(np.float32)
            if "mean" in kind: out.append(a.mean(axis=(2, 3)))
            if "std" in kind and a.shape[2] > 1:
                sd = a.std(axis=(2, 3))
                out.append(np.log(sd + 1e-3) if "log" in kind else sd)
    if "pooled" in kind: out.append(c.data["pooled"].astype(np.float32))
    return np.concatenate(out, 1)

kinds = sys.argv[2].split(",") if len(sys.argv) > 2 else ["pooled", "rgb-mean", "rgb-mean-std", "x-mean-std", "rgb-x-mean-std", "pooled+rgb-mean-std", "pooled+rgb-x-mean-std"]
scenes = sorted(set(map(str, tr.scenes)))
ytr = np.array(list(map(str, tr.scenes))); yva = np.array(list(map(str, va.scenes)))
for kind in kinds:
    Ftr, Fva = feats(tr, kind), feats(va, kind)
    row = []
    for H in scenes:
        known = [s for s in scenes if s != H]
        m = ytr != H
        lab = np.array([known.index(s) for s in ytr[m]])
        for name, sc in (("maha", MahalanobisScore()), ("maha-raw", MahalanobisScore(normalize=False))):
            sc.fit(features=Ftr[m], labels=lab)
            s = sc.score(features=Fva)
            r = evaluate_scores({"s": s[yva != H]}, {"s": s[yva == H]})["s"]
            row.append(f"{H[:4]}/{name} {r['auroc']:.3f}/{r['fpr95']:.2f}")
    print(f"{kind:24s} d={Ftr.shape[1]:4d} " + "  ".join(row), flush=True)
