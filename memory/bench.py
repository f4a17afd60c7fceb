"""Store benchmark: what logging costs the agent per frame, against a given inference time.

The goal (issue 4) is that the store never costs more than 5 % of a frame's inference time at demo
size. The benchmark logs frames the way the drive loop does (RGB + X PNGs, pooled features,
compact detections, a reservoir offer, a candidate add for flagged frames) into a fresh store and
reports frames/s, ms per frame and blob bytes per frame. The inference time is an input
(``frame_ms``): pass the detector's measured figure; the default is an assumption, not a measure.
"""
from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from memory.store import Store, StoreConfig

DEFAULT_FRAME_MS = 100.0  # assumed inference time per frame (10 frames/s); not measured here
GOAL_RATIO = 0.05


def synthetic_pair(rng: np.random.Generator, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A smooth image with sensor-like noise: compresses like a camera frame, not like noise."""
    small = rng.integers(0, 255, (max(size // 16, 2), max(size // 16, 2), 3), dtype=np.uint8)
    base = cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC).astype(np.int16)
    rgb = np.clip(base + rng.normal(0, 4, base.shape), 0, 255).astype(np.uint8)
    x = np.clip(base[..., 0] // 2 + 60 + rng.normal(0, 3, base.shape[:2]), 0, 255).astype(np.uint8)
    return rgb, x


def _log_stream(store: Store, pairs, feats, rng, size: int, images: bool,
                progress, label: str, background: bool = False,
                pace_s: float = 0.0) -> np.ndarray:
    """Log one frame per pair as the drive loop would; per-frame seconds seen by the caller
    (with ``background``, the cost of ``submit`` only; the writer thread does the rest)."""
    per = np.zeros(len(pairs))
    cand = store.candidates.open(0.0)
    logger = store.background_logger() if background else None
    for i, (rgb, x) in enumerate(pairs):
        flagged = i % 4 == 3
        n = int(rng.integers(0, 12))
        det = {"boxes": rng.uniform(0, size, (n, 4)), "scores": rng.uniform(size=n),
               "classes": rng.integers(0, 3, n)}
        args = (label, i, i / 10.0, "day", {"day": 0.8, "night": 0.2}, float(i % 7) / 7,
                flagged, "agnostic" if flagged else "day")
        kw = dict(rgb=rgb if images else None, x=x if images else None,
                  features={"pooled": feats[i]} if images else None, detections=det)
        t0 = time.perf_counter()
        if logger is not None:
            logger.submit(*args, **kw, reservoir=None if flagged else ("day", feats[i]),
                          candidate=(cand, i / 10.0, feats[i]) if flagged else None)
        else:
            fid = store.log_frame(*args, **kw, reservoir=None if flagged else ("day", feats[i]))
            if flagged:
                store.candidates.add(cand, fid, i / 10.0, feats[i])
        per[i] = time.perf_counter() - t0
        if pace_s:
            time.sleep(max(0.0, pace_s - per[i]))  # stands in for the frame's inference
        if progress is not None:
            progress(i + 1, len(pairs), label)
    if logger is not None:
        logger.close()
    return per


def run_bench(frames: int = 200, size: int = 256, frame_ms: float = DEFAULT_FRAME_MS,
              feature_dim: int = 576, root: str | Path | None = None, fsync: bool = True,
              seed: int = 0, paced_frames: int = 50,
              progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Log ``frames`` frames of ``size`` x ``size`` into a fresh store, three ways: with images
    and features on every frame (``full``, the headline), metadata only (``meta``: what a frame
    costs when the agent keeps no images for it), and ``full`` through a BackgroundLogger for
    ``paced_frames`` frames paced at ``frame_ms`` by sleeping (``background``: what the drive
    loop waits for when a writer thread logs; optimistic when inference keeps every core busy,
    since the sleep leaves the CPU to the writer).
    Returns the figures as a dict."""
    rng = np.random.default_rng(seed)
    pairs = [synthetic_pair(rng, size) for _ in range(frames)]
    feats = rng.normal(size=(frames, feature_dim)).astype(np.float32)
    tmp = None
    if root is None:
        tmp = tempfile.mkdtemp(prefix="rgbx-bench-")
        root = Path(tmp) / "store"
    store = Store.open(root, config=StoreConfig(fsync=fsync, seed=seed))
    try:
        t0 = time.perf_counter()
        full = _log_stream(store, pairs, feats, rng, size, True, progress, "full")
        total = time.perf_counter() - t0
        store.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")  # database size, not WAL size
        st = store.stats()
        meta = _log_stream(store, pairs, feats, rng, size, False, progress, "meta")
        n_bg = min(frames, paced_frames)
        fresh = [synthetic_pair(rng, size) for _ in range(n_bg)]  # new bytes: no dedupe
        bg = _log_stream(store, fresh, feats, rng, size, True, progress, "background",
                         background=True,
                         pace_s=frame_ms / 1000)
    finally:
        store.close()
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    ms, ms_meta = float(full.mean() * 1000), float(meta.mean() * 1000)
    return {"frames": frames, "size": size, "feature_dim": feature_dim, "fsync": fsync,
            "seconds": round(total, 3), "frames_per_s": round(frames / total, 1),
            "ms_per_frame": round(ms, 3),
            "ms_per_frame_p95": round(float(np.percentile(full, 95) * 1000), 3),
            "ms_per_frame_meta_only": round(ms_meta, 3),
            "ms_per_frame_background_submit": round(float(bg.mean() * 1000), 3),
            "background_paced_frames": n_bg,
            "blob_bytes_per_frame": round(st["blob_bytes"] / frames),
            "db_bytes_per_frame": round(st["db_bytes"] / frames),
            "frame_ms": frame_ms, "frame_ms_assumed": frame_ms == DEFAULT_FRAME_MS,
            "ratio_to_inference": round(ms / frame_ms, 4),
            "ratio_to_inference_meta_only": round(ms_meta / frame_ms, 4),
            "ratio_to_inference_background": round(float(bg.mean() * 1000) / frame_ms, 4),
            "goal_ratio": GOAL_RATIO, "meets_goal": ms / frame_ms <= GOAL_RATIO}
