"""Evaluation of every mode on a dataset: COCO mAP@0.5 / @0.75 / @[.5:.95] and per-class AP@0.5
(pycocotools), per scene and overall, bootstrap intervals over images, classifier top-1 per
scene, routing counts, and detections in the COCO results format.

The backbones and BiFPNs run once per batch and every mode reuses them (the modes differ only
in which maps reach which head), so evaluating five modes costs little more than one.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from detector.coco import CocoScorer, ground_truth_dict, paired_interval, percentile_interval, results_list
from detector.data import PreparedSet, make_batch, prepare
from detector.errors import ModelError
from detector.loop import Progress
from detector.late import late_fusion
from detector.model import LATE, Features, RGBXDetector
from detector.files import write_json

DEFAULT_MODES = ("rgb", "x", "late", "agnostic", "adaptive", "x-adapter")
ALL = "all"


def available_modes(model: RGBXDetector, modes: Sequence[str]) -> list[str]:
    """The requested modes this model can run (a fusion mode needs its set in the bank)."""
    out = []
    for m in modes:
        need = {"agnostic": "agnostic", "x-adapter": "x-adapter", "adaptive": model.config.fallback}.get(m)
        if m.startswith("fixed:"):
            need = m[len("fixed:"):]
        if need is None or need in model.sets:
            out.append(m)
    return out


@torch.no_grad()
def run_modes(model: RGBXDetector, ps: PreparedSet, modes: Sequence[str], batch_size: int = 8,
              min_confidence: float = 0.5, progress: Progress | None = None, onnx=None) -> dict:
    """Detections of every mode on ``ps`` plus scene probabilities and chosen sets; with ``onnx``
    (a detector.onnx_runtime.OnnxDetector of ``model``) its networks run on ONNX Runtime.

    Returns {"detections": mode -> [Detections], "sets": mode -> [set name or None],
    "probs": (N, S) array}."""
    was = model.training
    model.eval()
    dets = {m: [] for m in modes}
    sets = {m: [] for m in modes}
    probs_all = []
    try:
        for start in range(0, len(ps), batch_size):
            b = make_batch(ps, range(start, min(len(ps), start + batch_size)))
            if onnx is not None:
                r, t = (a.cpu().numpy() for a in model.inputs(b.rgb, b.x))
                rgb_maps, _pooled, logits = onnx.frame(r)
                probs = torch.softmax(torch.from_numpy(logits), dim=1)
                for m in modes:
                    cls, box, names = onnx.outputs(m, rgb_maps, t, probs, min_confidence)
                    dets[m] += model.decode(cls, box, img_scale=b.target["img_scale"])
                    sets[m] += names
                probs_all.append(probs.float().numpy())
                if progress is not None:
                    progress(min(len(ps), start + batch_size), len(ps), "evaluate (onnx)")
                continue
            r, t = model.inputs(b.rgb.to(model.device), b.x.to(model.device))
            rb = model.backbone("rgb", r)
            pooled = model.pool(rb, r)
            probs = model.classify(pooled)
            feats = Features(model.bifpn("rgb", rb), model.bifpn("x", model.backbone("x", t)), pooled)
            scale = b.target["img_scale"]
            single = {}  # each branch decoded once per batch: "late" fuses the two
            for m in modes:
                if m in ("rgb", "x", LATE):
                    for branch in ("rgb", "x") if m == LATE else (m,):
                        if branch not in single:
                            outs = model.branch_outputs(branch, getattr(feats, branch))
                            single[branch] = model.decode(*outs, img_scale=scale)
                    names = [None] * len(b.index)
                    dets[m] += single[m] if m != LATE else [
                        late_fusion(r, x, max_det=model.x.config.max_det_per_image)
                        for r, x in zip(single["rgb"], single["x"])]
                else:
                    names = model.route(probs, m, min_confidence)
                    f = feats
                    if any(n in model.bank and model.bank[n].has_xnorm for n in names):  # that set's own X maps
                        f = Features(feats.rgb, model.x_maps(t, names), pooled)
                    dets[m] += model.decode(*model.head_outputs(model.fuse(f, names), names), img_scale=scale)
                sets[m] += names
            probs_all.append(probs.float().cpu().numpy())
            if progress is not None:
                progress(min(len(ps), start + batch_size), len(ps), "evaluate")
    finally:
        model.train(was)
    return {"detections": dets, "sets": sets, "probs": np.concatenate(probs_all)}


def paired_gain(a_eval: dict, a_mode: str, b_eval: dict, b_mode: str, scene: str) -> dict | None:
    """a - b on ``scene`` of two ``evaluate`` results, with the interval of the difference over
    their shared bootstrap draws (same images, seed and count give the same resamples); the
    interval is None when either result has no draws (e.g. cached before they were kept)."""
    va, vb = a_eval["map50"].get(a_mode, {}).get(scene), b_eval["map50"].get(b_mode, {}).get(scene)
    if va is None or vb is None:
        return None
    da, db = (a_eval.get("draws") or {}).get(f"{a_mode}/{scene}"), (b_eval.get("draws") or {}).get(f"{b_mode}/{scene}")
    ci = paired_interval(da, db) if da and db and len(da) == len(db) else None
    return {"delta": _r(va - vb), "ci95": _round_ci(ci)}


def paired_verdict(gain: dict | None) -> str | None:
    """'higher' / 'lower' / 'tie' of a ``paired_gain`` by its interval (None without one)."""
    if not gain or gain.get("ci95") is None:
        return None
    lo, hi = gain["ci95"]
    return "higher" if lo > 0 else "lower" if hi < 0 else "tie"


def format_gain(gain: dict | None) -> str:
    """'+0.044 [+0.03, +0.06]' (the interval left out when there is none; '-' for no gain)."""
    if not gain or gain.get("delta") is None:
        return "-"
    ci = gain.get("ci95")
    return f"{gain['delta']:+.3f}" + (f" [{ci[0]:+.2f}, {ci[1]:+.2f}]" if ci else "")


def _round_ci(ci):
    return None if ci is None else [round(ci[0], 4), round(ci[1], 4)]


# (fused, control) pairs whose paired difference is reported: fusion must beat each control on
# the same images (the x-adapter control separates fusion from the gain of any trained adapter;
# late fusion is what fusing the outputs gives without any training)
DIFF_PAIRS = [(f, c) for f in ("agnostic", "adaptive") for c in ("rgb", "x", "x-adapter", "late")]


def _r(v):
    return None if v is None else round(float(v), 4)


def evaluate(model: RGBXDetector, dataset, modes: Sequence[str] = DEFAULT_MODES, split: str | None = "test",
             indices: Sequence[int] | None = None, batch_size: int = 8, min_confidence: float = 0.5,
             n_boot: int = 200, seed: int = 0, progress: Progress | None = None,
             prepared: PreparedSet | None = None, keep_detections: bool = False, onnx=None) -> dict:
    """Score ``modes`` on ``dataset`` (items of ``split``, or ``indices``; all when both None).

    Returns a JSON-ready dict: map50 / map75 / map as mode -> scene -> value with an ``all``
    entry, ap50_per_class (mode -> scene -> class -> AP), ci95_map50 (same shape, seeded
    bootstrap over images, ``n_boot`` resamples), classifier_top1 (scene -> top-1, ``all``;
    scenes the classifier does not know are left out), routing (mode -> scene -> set -> count),
    images per scene, and modes_skipped (fusion modes whose set the bank lacks). With
    ``keep_detections`` the raw per-mode detections are returned under ``_detections`` (not JSON).
    ``onnx``: run the networks on ONNX Runtime (see ``run_modes``)."""
    if list(dataset.class_names) != list(model.class_names):
        raise ModelError(f"dataset classes {list(dataset.class_names)} differ from the model's {model.class_names}")
    if prepared is None:
        if indices is None:
            indices = dataset.indices(split=split) if split is not None else list(range(len(dataset)))
            if not indices and split is not None:
                raise ModelError(f"dataset has no {split!r} split (use --split all, or render splits)")
        prepared = prepare(dataset, indices, model.image_size)
    ps = prepared
    run = available_modes(model, modes)
    if onnx is not None and not all(onnx.runs(m) for m in run):
        raise ModelError(f"the ONNX runtime does not run mode {next(m for m in run if not onnx.runs(m))!r}")
    out = run_modes(model, ps, run, batch_size, min_confidence, progress, onnx=onnx)
    scenes = [s if s is not None else "(none)" for s in ps.scenes]
    scene_names = list(dict.fromkeys(scenes))
    groups = {s: [i for i, x in enumerate(scenes) if x == s] for s in scene_names}
    groups[ALL] = list(range(len(ps)))
    gts = [ps.gt_original(i) for i in range(len(ps))]
    gt = ground_truth_dict(ps.image_ids, ps.orig_size, [g[0] for g in gts], [g[1] for g in gts], ps.class_names)
    res: dict = {"modes": run, "modes_skipped": [m for m in modes if m not in run], "scenes": scene_names,
                 "images": {s: len(g) for s, g in groups.items()}, "n_boot": n_boot, "seed": seed,
                 "min_confidence": min_confidence,
                 "map50": {}, "map75": {}, "map": {}, "ap50_per_class": {}, "ci95_map50": {}, "routing": {}}
    draws: dict[tuple[str, str], list] = {}
    for m in run:
        scorer = CocoScorer(gt, results_list(ps.image_ids, out["detections"][m]))
        for key in ("map50", "map75", "map", "ap50_per_class", "ci95_map50"):
            res[key][m] = {}
        for s, pos in groups.items():
            st = scorer.stats(pos)
            res["map50"][m][s], res["map75"][m][s], res["map"][m][s] = _r(st["map50"]), _r(st["map75"]), _r(st["map"])
            res["ap50_per_class"][m][s] = {c: _r(v) for c, v in st["ap50_per_class"].items()}
            draws[m, s] = scorer.bootstrap_values(pos, n_boot, seed)
            res["ci95_map50"][m][s] = _round_ci(percentile_interval(draws[m, s]))
        res["routing"][m] = {s: _count([out["sets"][m][i] for i in groups[s]]) for s in scene_names}
    # the bootstrap values per "mode/scene": another evaluation on the same images can be paired
    res["draws"] = {f"{m}/{s}": v for (m, s), v in draws.items()}
    res["diff_map50"] = {f"{f}-{c}": {s: paired_gain(res, f, res, c, s) for s in groups}  # "fused-control"
                         for f, c in DIFF_PAIRS if f in run and c in run}
    known = list(model.scenes)
    top = out["probs"].argmax(1) if known else np.zeros(len(ps), np.int64)
    cls_top1 = {}
    for s, pos in groups.items():
        pos = [i for i in pos if scenes[i] in known]
        if pos and known:
            cls_top1[s] = _r(np.mean([known[top[i]] == scenes[i] for i in pos]))
    res["classifier_top1"] = cls_top1
    if keep_detections:
        res["_detections"] = out["detections"]
        res["_image_ids"] = ps.image_ids.tolist()
    return res


def _count(names) -> dict:
    out: dict = {}
    for n in names:
        key = "(own head)" if n is None else n
        out[key] = out.get(key, 0) + 1
    return out


def write_detections(path: str | Path, image_ids: Sequence[int], dets) -> Path:
    """Detections as a COCO results JSON list (image ids as in the dataset), written atomically."""
    return write_json(path, results_list(image_ids, dets))


def format_table(res: dict, key: str = "map50") -> str:
    """A readable mode x scene table of ``key``; mAP@0.5 cells carry the bootstrap interval."""
    cols = res["scenes"] + [ALL]
    with_ci = key == "map50"
    width = max([22 if with_ci else 7] + [len(c) + 1 for c in cols])
    title = f"{key} (95% bootstrap CI over images, {res['n_boot']} resamples)" if with_ci else key
    name_w = max([11] + [len(p) + 1 for p in res.get("diff_map50", {}) if with_ci])
    lines = [title, "mode".ljust(name_w) + "".join(c.rjust(width) for c in cols)]
    for m in res["modes"]:
        cells = []
        for c in cols:
            v = res[key][m].get(c)
            cell = "-" if v is None else f"{v:.3f}"
            ci = res["ci95_map50"][m].get(c) if with_ci else None
            cells.append((cell + (f" [{ci[0]:.2f},{ci[1]:.2f}]" if ci else "")).rjust(width))
        lines.append(m.ljust(name_w) + "".join(cells))
    if with_ci and res.get("diff_map50"):
        lines.append("paired differences (same bootstrap draws; an interval above 0 is a real gain)")
        for pair, by_scene in res["diff_map50"].items():
            lines.append(pair.ljust(name_w) + "".join(format_gain(by_scene.get(c)).rjust(width) for c in cols))
    top1 = res.get("classifier_top1", {})
    if top1:
        lines.append("classifier top-1: " + ", ".join(f"{s} {v:.3f}" for s, v in top1.items()))
    if res.get("modes_skipped"):
        lines.append("skipped (set not in bank): " + ", ".join(res["modes_skipped"]))
    return "\n".join(lines)
