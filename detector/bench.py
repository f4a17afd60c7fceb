"""Performance figures of issue 3, all measured in ONE run on the same frames: per-frame latency
of rgb / agnostic / adaptive (batch 1 and 8, mixed scenes), the ratios adaptive/agnostic and
agnostic/single beside the bound that sequential compute allows from component timings
((2 x (backbone + BiFPN) + fusion set + head) / (backbone + BiFPN + head), with head = head +
decode because predict() decodes in both modes), fusion-set training
time per epoch from the cache vs from full forward passes, cache build time, and peak memory.

Timings are medians of repeats after a warm-up, the timed functions taking turns item by item
(``timed_many``); on CUDA every timed region is synchronised.
"""
from __future__ import annotations

import resource
import statistics
import time
from typing import Callable

import torch

from detector.cache import FeatureCache
from detector.config import TrainConfig
from detector.data import PreparedSet, make_batch
from detector.loop import Progress
from detector.model import RGBXDetector
from detector.train_fusion import train_fusion_set, train_fusion_set_full

BENCH_SET = "bench-scratch"  # temporary set trained for the epoch timings, removed after


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def timed_many(fns: dict[str, Callable[[int], object]], n: int, dev: torch.device, repeats: int = 5,
               warmup: int = 1) -> dict[str, float]:
    """Median over repeats of the seconds each ``fn(k)`` takes summed over the items k < n
    (frames or batches). The functions take turns on every item, each item starting one
    function later than the last, so load that drifts over seconds falls on all of them alike.
    (A whole pass of one function before the next let a slow spell land on one mode:
    adaptive/agnostic read 1.011 one day and 1.041 another on the same code.) On CUDA every
    item is synchronised, so GPU figures from before this change overlapped more."""
    names = list(fns)
    turn = 0
    for _ in range(warmup):
        for k in range(n):
            for name in names:
                fns[name](k)
    _sync(dev)
    times: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(repeats):
        total = dict.fromkeys(names, 0.0)
        for k in range(n):
            turn += 1
            for j in range(len(names)):
                name = names[(j + turn) % len(names)]
                t = time.perf_counter()
                fns[name](k)
                _sync(dev)
                total[name] += time.perf_counter() - t
        for name in names:
            times[name].append(total[name])
    return {name: statistics.median(v) for name, v in times.items()}


def mixed_order(ps: PreparedSet, n: int) -> list[int]:
    """Up to ``n`` indices interleaving the scenes (so every batch of 8 mixes scenes)."""
    by_scene: dict = {}
    for i, s in enumerate(ps.scenes):
        by_scene.setdefault(s, []).append(i)
    order, k = [], 0
    while len(order) < min(n, len(ps)):
        for idx in by_scene.values():
            if k < len(idx) and len(order) < n:
                order.append(idx[k])
        k += 1
    return order


@torch.no_grad()
def latency(model: RGBXDetector, ps: PreparedSet, order: list[int], batch: int, repeats: int) -> dict:
    """Seconds per frame of each mode at ``batch`` frames per call, and the component times."""
    dev = model.device
    model.eval()
    batches = [order[i: i + batch] for i in range(0, len(order) - batch + 1, batch)] or [order]
    data = [make_batch(ps, idx).to(dev) for idx in batches]
    frames = sum(len(b.index) for b in data)
    modes = [m for m in ("rgb", "x", "agnostic", "adaptive") if m in ("rgb", "x") or "agnostic" in model.sets]
    out = timed_many({m: (lambda k, m=m: model.predict(data[k].rgb, data[k].x, mode=m)) for m in modes},
                     len(data), dev, repeats)
    out = {m: v / frames for m, v in out.items()}

    # components on the same frames
    inputs = [model.inputs(b.rgb, b.x) for b in data]
    feats = [model.frozen_features(b.rgb, b.x) for b in data]
    fns = {"rgb_backbone_bifpn": lambda k: model.bifpn("rgb", model.backbone("rgb", inputs[k][0])),
           "x_backbone_bifpn": lambda k: model.bifpn("x", model.backbone("x", inputs[k][1]))}
    if "agnostic" in model.sets:
        fused = [model.fuse(f, ["agnostic"] * len(f)) for f in feats]
        fns |= {"fusion_set": lambda k: model.fuse(feats[k], ["agnostic"] * len(feats[k])),
                "head": lambda k: model.head_outputs(fused[k]),
                "classifier": lambda k: model.classify(feats[k].pooled),
                "head_decode": lambda k: model.decode(*model.head_outputs(fused[k]))}
    comp = {k: v / frames for k, v in timed_many(fns, len(data), dev, repeats).items()}
    return {"per_frame_s": out, "components_s": comp, "frames": frames}


@torch.no_grad()
def runtime_latency(model: RGBXDetector, onnx, ps: PreparedSet, order: list[int], repeats: int,
                    batches: tuple[int, ...] = (1, 8)) -> dict:
    """Seconds per frame of rgb / agnostic / adaptive on eager torch and on ``onnx`` (a
    detector.onnx_runtime.OnnxDetector of the same stack), interleaved on the same frames, and
    the ratio eager/onnx (how many times faster ONNX Runtime is)."""
    model.eval()
    out: dict = {}
    for batch in batches:
        data = [make_batch(ps, order[i: i + batch]) for i in range(0, len(order) - batch + 1, batch)]
        frames = sum(len(b.index) for b in data)
        fns = {}
        for mode in ("rgb", "agnostic", "adaptive"):
            fns[f"eager/{mode}"] = lambda k, m=mode: model.predict(data[k].rgb, data[k].x, mode=m)
            fns[f"onnx/{mode}"] = lambda k, m=mode: onnx.predict(data[k].rgb, data[k].x, mode=m)
        t = {k: v / frames for k, v in timed_many(fns, len(data), model.device, repeats).items()}
        row = {rt: {m: t[f"{rt}/{m}"] for m in ("rgb", "agnostic", "adaptive")} for rt in ("eager", "onnx")}
        row["eager_over_onnx"] = {m: t[f"eager/{m}"] / t[f"onnx/{m}"] for m in ("rgb", "agnostic", "adaptive")}
        row["adaptive_over_agnostic"] = {rt: row[rt]["adaptive"] / row[rt]["agnostic"] for rt in ("eager", "onnx")}
        row["frames"] = frames
        out[f"batch{batch}"] = row
    return out


def format_runtime(res: dict) -> str:
    """The eager-vs-ONNX table as lines."""
    lines = [f"runtime (ms/frame, {res['image_size']} px, {res['threads']} threads): eager | onnx | eager/onnx"]
    for key, row in res["runtimes"].items():
        for m in ("rgb", "agnostic", "adaptive"):
            lines.append(f"  {key} {m:<9} {row['eager'][m] * 1000:7.2f} | {row['onnx'][m] * 1000:7.2f} | "
                         f"{row['eager_over_onnx'][m]:.2f}x")
        a = row["adaptive_over_agnostic"]
        lines.append(f"  {key} adaptive/agnostic: eager {a['eager']:.3f}, onnx {a['onnx']:.3f} (goal <= 1.03)")
    return "\n".join(lines)


def peak_memory() -> dict:
    """Peak resident memory of this process (and CUDA allocations when on a GPU), in MiB."""
    out = {"peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    if torch.cuda.is_available():
        out["peak_cuda_mib"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    return out


def bench(model: RGBXDetector, ps: PreparedSet, frames: int = 32, repeats: int = 5,
          train_items: int = 64, batch_size: int = 8, progress: Progress | None = None) -> dict:
    """Every figure of the module docstring on ``ps`` (a prepared test set, mixed scenes)."""
    dev = model.device
    order = mixed_order(ps, frames)
    res: dict = {"device": str(dev), "threads": torch.get_num_threads(), "image_size": model.image_size,
                 "preset": model.config.preset, "frames": len(order), "repeats": repeats}
    for b in (1, 8):
        res[f"batch{b}"] = lat = latency(model, ps, order, b, repeats)
        pf, comp = lat["per_frame_s"], lat["components_s"]
        if "agnostic" in pf:
            # predict() includes decoding (top-k + NMS) in both modes, so the head term is head + decode
            single = comp["rgb_backbone_bifpn"] + comp["head_decode"]
            bound = (comp["rgb_backbone_bifpn"] + comp["x_backbone_bifpn"] + comp["fusion_set"] + comp["head_decode"]) / single
            lat["ratios"] = {"adaptive_over_agnostic": pf["adaptive"] / pf["agnostic"],
                             "agnostic_over_rgb": pf["agnostic"] / pf["rgb"],
                             "sequential_bound": bound,
                             "agnostic_over_bound": (pf["agnostic"] / pf["rgb"]) / bound}
        if progress is not None:
            progress(b, 8, f"latency batch {b}")

    # fusion-set training: one epoch from the cache vs one from full forward passes
    sub = ps.subset(order[:train_items] if len(order) >= train_items else mixed_order(ps, train_items))
    t = time.perf_counter()
    cache = FeatureCache.build(model, sub, batch_size=batch_size)
    _sync(dev)
    res["cache_build_s"] = time.perf_counter() - t
    res["cache_bytes_per_item"] = cache.nbytes() // max(1, len(cache))
    cfg = TrainConfig(batch_size=batch_size, max_epochs=2, patience=100, warmup_steps=0, lr=1e-4)
    try:
        m_cache = train_fusion_set(model, BENCH_SET, cache, cache.subset([0]), init_from=None, cfg=cfg)
        m_full = train_fusion_set_full(model, BENCH_SET, sub, cache.subset([0]), cfg=cfg)
    finally:
        if BENCH_SET in model.sets:
            model.remove_set(BENCH_SET)
    # the second epoch of each (the first pays one-off costs: allocation, jit, caches)
    ec, ef = m_cache["history"][-1]["epoch_seconds"], m_full["history"][-1]["epoch_seconds"]
    res["fusion_epoch"] = {"items": len(sub), "batch_size": batch_size, "cache_s": ec, "full_forward_s": ef,
                           "speedup": ef / ec if ec > 0 else None}
    res["memory"] = peak_memory()
    return res


def format_bench(res: dict) -> str:
    """The figures as a short readable report."""
    lines = [f"device {res['device']} ({res['threads']} threads), preset {res['preset']}, "
             f"{res['image_size']} px, {res['frames']} mixed-scene frames, median of {res['repeats']}"]
    for b in (1, 8):
        lat = res[f"batch{b}"]
        pf = ", ".join(f"{m} {v * 1000:.2f} ms" for m, v in lat["per_frame_s"].items())
        lines.append(f"batch {b}: per frame {pf}")
        comp = ", ".join(f"{k} {v * 1000:.2f}" for k, v in lat["components_s"].items())
        lines.append(f"  components (ms/frame): {comp}")
        r = lat.get("ratios")
        if r:
            lines.append(f"  adaptive/agnostic {r['adaptive_over_agnostic']:.3f} (goal <= 1.03); agnostic/rgb "
                         f"{r['agnostic_over_rgb']:.3f} vs sequential bound {r['sequential_bound']:.3f} "
                         f"(ratio {r['agnostic_over_bound']:.3f}, goal within 5 %)")
    fe = res["fusion_epoch"]
    sp = "-" if fe["speedup"] is None else f"{fe['speedup']:.1f}x"
    lines.append(f"fusion-set epoch ({fe['items']} items, batch {fe['batch_size']}): cache {fe['cache_s']:.3f} s, "
                 f"full forward {fe['full_forward_s']:.3f} s, speed-up {sp}; cache build {res['cache_build_s']:.2f} s, "
                 f"{res['cache_bytes_per_item'] / 1024:.0f} KiB/item")
    lines.append("memory: " + ", ".join(f"{k} {v}" for k, v in res["memory"].items()))
    return "\n".join(lines)
