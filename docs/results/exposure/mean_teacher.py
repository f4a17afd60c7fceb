"""The mean-teacher label arm on one hidden scene, at a fixed number of epochs (no ground truth in
the buffer; docs/results/exposure.md, "A mean teacher"):

    python docs/results/exposure/mean_teacher.py SCENE W --split val --epochs E
    python docs/results/exposure/mean_teacher.py --choose W1 W2 ...   # the val rows: mean gain per (epochs, mode)
    python docs/results/exposure/mean_teacher.py --table W1 W2 ...    # the test rows, recovery against the shipped oracle

W: a work folder (world, stack, exposure-SCENE.json), one per (scene, epochs). The choice rule,
fixed before the val rows ran: the (epochs, mode) with the best mean paired gain over the
fallback across the hidden scenes' val stills.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
from pathlib import Path

import torch

from adapt.study.exposure import run_exposure
from scenarios.loso import get_plan


def choose(folders: list[Path]) -> None:
    gains: dict[tuple[int, str], dict[str, float]] = {}
    for w in folders:
        for f in w.glob("exposure-*.json"):
            run = json.loads(f.read_text())
            for r in run["rows"]:
                for mode, g in (r.get("by_mode") or {}).items():
                    gains.setdefault((run["epochs"], mode), {})[run["scene"]] = g["vs_fallback"]["delta"]
    scenes = sorted({s for v in gains.values() for s in v})
    print("| epochs | mode | " + " | ".join(scenes) + " | mean |")
    print("|---" * (len(scenes) + 3) + "|")
    for (e, mode), g in sorted(gains.items(), key=lambda kv: -statistics.mean(kv[1].values())):
        cells = " | ".join(f"{g[s]:+.3f}" if s in g else "-" for s in scenes)
        print(f"| {e} | {mode} | {cells} | {statistics.mean(g.values()):+.3f} ({len(g)} scenes) |")


def table(folders: list[Path]) -> None:
    """Test rows with recovery = gain / the shipped oracle's gap (recovery-shipped.json)."""
    gaps = json.loads((Path(__file__).resolve().parent / "recovery-shipped.json").read_text())["scenes"]
    print("| hidden scene | epochs | mode | mAP@0.5 | minus agnostic | minus x-adapter | recovery | teacher precision / "
          "recall, first -> last epoch | x alone after (before) |")
    print("|---" * 9 + "|")
    for w in folders:
        for f in sorted(w.glob("exposure-*.json")):
            run = json.loads(f.read_text())
            for r in run["rows"]:
                g, q = gaps[run["scene"]]["oracle_gap"], r["teacher_epochs"]
                fmt = lambda d: f"{d['delta']:+.3f} [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}]"  # noqa: E731
                first = f"{r['pseudo']['precision']} / {r['pseudo']['recall']}"
                print(f"| {run['scene']} | {run['epochs']} | {r['mode']} | {r['map50']:.3f} | {fmt(r['vs_fallback'])} | "
                      f"{fmt(r['vs_x_adapter'])} | {r['vs_fallback']['delta'] / g['delta']:.2f} | {first} -> "
                      f"{q[-1]['precision']} / {q[-1]['recall']} | {r['x_alone']:.3f} ({run['base']['x']:.3f}) |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", nargs="?")
    ap.add_argument("work", type=Path, nargs="?")
    ap.add_argument("--split", default="val", choices=("val", "test"))
    ap.add_argument("--epochs", type=int, default=None, help="fixed epochs of each fit (default MT_EPOCHS)")
    ap.add_argument("--choose", type=Path, nargs="+", help="rank the val rows of these work folders")
    ap.add_argument("--table", type=Path, nargs="+", help="the test rows of these work folders, with recovery")
    a = ap.parse_args()
    if a.choose or a.table:
        choose(a.choose) if a.choose else table(a.table)
        return
    torch.set_num_threads(1)
    plan = dataclasses.replace(get_plan("demo"), protocol="deploy")
    run_exposure(plan, a.scene, a.work, [600], ["x-bn+set"], split=a.split, epochs=a.epochs,
                 log=lambda line: print(line, flush=True), labels=("mean-teacher",))


if __name__ == "__main__":
    main()
