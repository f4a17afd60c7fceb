"""`rgbx viz`: detections of a few frames on RGB and X per mode, and the per-scene channel-attention
plot of the paper's figure (each scene's own set on that scene's frames, plus agnostic).

Everything is validated (models, dataset, modes, scenes, output folder) before the first file is
written; the PNGs appear atomically.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from adapt.cli._common import threads_option
from detector.errors import ModelError


def _csv(text: Optional[str]) -> list[str]:
    return [t.strip() for t in (text or "").split(",") if t.strip()]


def pick_frames(ds, scenes: list[str], split: Optional[str], frames: int) -> list[int]:
    """``frames`` indices taken round-robin over ``scenes`` (first items of each scene in the
    split), so every scene shows up before any shows twice."""
    per = {s: ds.indices({s}, split) for s in scenes}
    out: list[int] = []
    k = 0
    while len(out) < frames and any(k < len(v) for v in per.values()):
        out += [v[k] for v in per.values() if k < len(v)][: frames - len(out)]
        k += 1
    return out


def viz_cmd(
    models: Path = typer.Option(..., "--models", help="model directory"),
    data: Path = typer.Option(..., "--data", help="dataset folder (any registered format)"),
    out: Path = typer.Option(..., "--out", help="folder for detections.png, attention.png, attention.json"),
    split: str = typer.Option("test", "--split", help="split to draw from (all = every item)"),
    frames: int = typer.Option(4, "--frames", help="frames in the detection grid (round-robin over scenes)"),
    modes: str = typer.Option("rgb,x,agnostic,adaptive", "--modes", help="comma-separated modes (fixed:NAME too)"),
    scenes: Optional[str] = typer.Option(None, "--scenes", help="comma-separated scenes (default: all in the split)"),
    threshold: float = typer.Option(0.3, "--threshold", help="draw predictions with score >= this"),
    attention_frames: int = typer.Option(64, "--attention-frames", help="frames per scene averaged for attention"),
    min_confidence: float = typer.Option(0.5, "--min-confidence", min=0.0, max=1.0, help="adaptive: route to a scene set only above this"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    threads: Optional[int] = threads_option(),
    as_json: bool = typer.Option(False, "--json", help="print files and X shares as one JSON object"),
) -> None:
    """Detections per mode on RGB | X, and normalised channel attention per scene (PNG)."""
    from adapt.cli._common import emit as _emit
    from adapt.cli._common import open_data, progress_bar, set_threads
    from adapt.study.viz import (NORMALISATION, attention_profile, attention_share, check_modes, detection_grid,
                                 plot_attention, write_atomic)
    from detector.checkpoint import load_models

    set_threads(threads)
    if frames < 1 or attention_frames < 1:
        raise ModelError("--frames and --attention-frames must be at least 1")
    if not 0.0 <= threshold <= 1.0:
        raise ModelError(f"--threshold {threshold} is outside 0..1")
    if out.exists() and not out.is_dir():
        raise ModelError(f"--out {out}: exists and is not a folder")
    model = load_models(models, device=device)
    mode_list = check_modes(model, _csv(modes))
    ds = open_data(data, model.class_names)
    sp = None if split == "all" else split
    present = [s for s in ds.scenes if ds.indices({s}, sp)]
    if not present:
        raise ModelError(f"{data}: no frames in split {split!r} (use --split all?)")
    chosen = list(dict.fromkeys(_csv(scenes))) or present
    unknown = [s for s in chosen if s not in present]
    if unknown:
        raise ModelError(f"unknown scene {unknown[0]!r} in split {split!r} of {data}; known: {', '.join(present)}")
    if "agnostic" not in model.sets:
        raise ModelError(f"{models}: the bank has no agnostic set (sets: {', '.join(model.sets) or 'none'})")

    profiles, shares = {}, {}
    with progress_bar("viz") as progress:
        for k, s in enumerate(chosen):  # attention first: all computing is done before any file is written
            idx = ds.indices({s}, sp)[:attention_frames]
            shares[s] = {}
            for name in dict.fromkeys((s, "agnostic")):  # column 1: the scene's own set, column 2: agnostic
                if name not in model.sets:
                    profiles[f"{s}: no set of its own in the bank"] = None
                    continue
                p = attention_profile(model, ds, idx, name)
                profiles[f"set {name} on {s} ({len(idx)} frames)"] = p
                shares[s][name] = round(attention_share(p), 4)
            progress(k + 1, len(chosen), f"attention {s}")
        det_path = detection_grid(model, ds, pick_frames(ds, chosen, sp, frames), mode_list, out / "detections.png",
                                  score_threshold=threshold, min_confidence=min_confidence, progress=progress)
    att_path = plot_attention(profiles, out / "attention.png", ncols=2,
                              title="normalised channel attention (divided by the max; RGB crimson, X black)")
    summary = {"normalisation": NORMALISATION, "x_share": shares,
               "profiles": {k: np.round(p, 5).tolist() for k, p in profiles.items() if p is not None}}
    js = write_atomic(out / "attention.json", lambda f: f.write_text(json.dumps(summary, indent=1)))
    files = [str(det_path), str(att_path), str(js)]
    lines = [f"wrote {f}" for f in files] + ["X share of channel attention (mean X / (mean X + mean RGB)):"]
    lines += [f"  {s:<12} " + ", ".join(f"set {n} {v:.3f}" for n, v in d.items()) for s, d in shares.items()]
    _emit({"files": files, "x_share": shares, "modes": mode_list, "scenes": chosen}, as_json, "\n".join(lines))


def register(app: typer.Typer) -> None:
    """Add `rgbx viz` to the app."""
    app.command("viz")(viz_cmd)
