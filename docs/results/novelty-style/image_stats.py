"""Why the monitor reads image statistics (standardised) beside the style statistics (L2).

Usage: python image_stats.py REPORT REPORT2 REAL
  REPORT  = a `rgbx loso --plan demo --protocol paper` folder (its oracle's detectors saw every scene)
  REPORT2 = a `rgbx loso --plan demo --hide fog --protocol deploy` folder (detectors never saw fog)
  REAL    = a folder holding the real sample pairs as msrs/ and llvip/ (any reader's format)
Prints, per hidden scene: AUROC / FPR@95TPR of the hidden scene's VALIDATION stills against the
known ones (fit on known train stills, threshold on known validation stills), and the fraction of
the LOSO drive's known-segment frames over that threshold (raw, before the hysteresis); then the
same feature choices on the real samples in REAL (tiny: 50 MSRS and 47 LLVIP pairs, 20 random
halvings)."""
import sys
from pathlib import Path

import numpy as np
import torch

from adapt.novelty.monitor import MonitorConfig, NoveltyMonitor
from adapt.novelty.metrics import evaluate_scores
from detector.checkpoint import load_models
from detector.data import prepare, prepare_sample, prepare_samples, to_unit
from detector.frame_stats import IMAGE_STATS, image_statistics, style_statistics
from scenarios.drive import iter_drive
from scenarios.loso import get_plan
from scenarios.paired import PairedDataset
from scenarios.readers import open_dataset

torch.set_num_threads(1)
REAL = Path(sys.argv[3]) if len(sys.argv) > 3 else None  # the real sample pairs (not in the repository)


@torch.no_grad()
def vectors(model, rgb_u8, x_u8) -> np.ndarray:
    """[style statistics of RGB backbone maps 1-2 | image statistics], as the product's frame vector."""
    out = []
    for a in range(0, len(rgb_u8), 32):
        rgb, x = to_unit(rgb_u8[a:a + 32]), to_unit(x_u8[a:a + 32])
        r, _ = model.inputs(rgb, x)
        style = style_statistics(model.backbone("rgb", r)[:2])
        out.append(torch.cat(style + [image_statistics(rgb)], 1).numpy())
    return np.concatenate(out)


def choices(d: int) -> dict[str, dict]:
    s, i = [0, d - IMAGE_STATS], [d - IMAGE_STATS, d]
    return {"style (L2)": {"columns": s}, "image (raw)": {"columns": i, "normalize": False},
            "style+image (L2 together)": {"columns": [0, d]},
            "style (L2) + image (z) [adopted]": {"columns": s, "zscore_columns": i}}


def monitor(cfg, train, labels, val):
    mon = NoveltyMonitor(MonitorConfig(score="mahalanobis", **cfg)).fit(features=train, labels=labels)
    mon.calibrate(features=val)
    return mon


def synthetic(report: str, model_dir: str, hidden: list[str]) -> None:
    ds, model, plan = PairedDataset(f"{report}/world"), load_models(f"{report}/{model_dir}").eval(), get_plan("demo")

    def split(name):
        idx = ds.indices(split=name)
        ps = prepare(ds, idx, model.image_size)
        return vectors(model, ps.rgb, ps.x), np.array([ds.infos[i].scene for i in idx])

    (ftr, ytr), (fva, yva) = split("train"), split("val")
    for h in hidden:
        drive = list(iter_drive(plan.drive(h)))
        ps = prepare_samples(drive, len(drive), model.image_size, model.class_names)
        fdr, ydr = vectors(model, ps.rgb, ps.x), np.array([s.scene for s in drive])
        kn = sorted(set(ytr) - {h})
        m, mv = ytr != h, yva != h
        for name, cfg in choices(ftr.shape[1]).items():
            mon = monitor(cfg, ftr[m], np.array([kn.index(s) for s in ytr[m]]), fva[mv])
            s = mon.score(features=fva)
            r = evaluate_scores({"s": s[mv]}, {"s": s[~mv]})["s"]
            over = np.mean(mon.predict(features=fdr[ydr != h]))
            print(f"{Path(report).name:12s} {h:9s} {name:34s} AUROC {r['auroc']:.3f} FPR95 {r['fpr95']:.3f} "
                  f"known drive frames over {over:.2f}", flush=True)


def real(model_dir: str) -> None:
    model = load_models(model_dir).eval()

    def load(name):
        ds = open_dataset(REAL / name)
        samples = [ds.load(i) for i in range(len(ds))]
        ps = [prepare_sample(s, model.image_size) for s in samples]
        return (vectors(model, np.stack([p["rgb"] for p in ps]), np.stack([p["x"] for p in ps])),
                np.array([s.scene for s in samples]))

    (msrs, ym), (llvip, _) = load("msrs"), load("llvip")
    cases = (("MSRS day, fit on MSRS night", msrs[ym == "night"], msrs[ym == "day"]),
             ("LLVIP (another camera), fit on MSRS", msrs, llvip),
             ("MSRS night, fit on LLVIP", llvip, msrs[ym == "night"]))
    for case, known, novel in cases:
        rng = np.random.default_rng(0)
        res = {name: [] for name in choices(known.shape[1])}
        for _ in range(20):
            p = rng.permutation(len(known))
            fit, held = known[p[:len(p) // 2]], known[p[len(p) // 2:]]
            for name, cfg in choices(known.shape[1]).items():
                mon = NoveltyMonitor(MonitorConfig(score="mahalanobis", **cfg)).fit(features=fit)
                res[name].append(evaluate_scores({"s": mon.score(features=held)},
                                                 {"s": mon.score(features=novel)})["s"]["auroc"])
        for name, v in res.items():
            print(f"real {case:36s} {name:34s} AUROC {np.mean(v):.3f} (min {np.min(v):.3f})", flush=True)


if __name__ == "__main__":
    if REAL is None:
        sys.exit("usage: python image_stats.py REPORT REPORT2 REAL (see the docstring)")
    report, report2 = sys.argv[1], sys.argv[2]
    real(f"{report}/oracle")
    synthetic(report2, "fog/baseline", ["fog"])
    synthetic(report, "oracle", ["day", "fog", "night", "overcast", "snow"])
