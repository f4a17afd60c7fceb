"""The adapted bank after the product's job at the curve's largest exposure, one hidden scene a
row, with the issue's checks: beats both rivals beyond the paired interval, the kept module is a
trained one, recovery of the oracle gap, known scenes not below noise, old-scene top-1 drop.

    python docs/results/exposure/bank/table.py [FOLDER [RECOVERY]] > FOLDER/table.md

Reads FOLDER/exposure-SCENE.json (default: this script's folder; `rgbx loso ... --exposure 2400
--variants job --out W`, copied from W) and the oracle's figures on the same test stills from
RECOVERY (recovery.py's output; default ../recovery.json, the session-17 oracle's;
../recovery-shipped.json is the shipped demo-oracle's). A kept module is a trained one unless the gate kept a plain copy
of a bank set: a copy of a set that carries the normalisation the job trained on the buffer is a
trained module (per-scene normalisation is one of the module kinds the design measures).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from adapt.study.exposure_plot import kept_label

HERE = Path(__file__).resolve().parent
SCENES = ("night", "snow", "day", "fog", "overcast")


def _g(g: dict | None) -> str:
    if not g:
        return "-"
    lo, hi = g["ci95"]
    s = f"{g['delta']:+.3f} [{lo:+.3f}, {hi:+.3f}]"
    return f"**{s}**" if lo > 0 else s


def main() -> None:
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE
    rec_file = Path(sys.argv[2]) if len(sys.argv) > 2 else HERE.parent / "recovery.json"
    oracle = json.loads(rec_file.read_text())["scenes"]
    print("| hidden scene | job: gate, kept | adapted bank mAP@0.5 | minus agnostic | minus x-adapter | recovery "
          "(oracle adaptive) | known scenes, worst paired change | old-scene top-1 before -> after | job seconds | "
          "all five checks |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    met = 0
    for scene in SCENES:
        path = folder / f"exposure-{scene}.json"
        if not path.is_file():
            print(f"| {scene} | not run | | | | | | | | |")
            continue
        run = json.loads(path.read_text())
        r = next(r for r in run["rows"] if r["variant"] == "job")
        jobs = r.get("jobs") or [r["job"]]  # the agent's split may queue several jobs
        accepted = [i for i in jobs if i["accepted"]]
        j, o = {**r["job"], **(accepted[0] if accepted else jobs[0])}, oracle[scene]
        agn = run["base"]["agnostic"]
        rec = (r["map50"] - agn) / (o["oracle_adaptive"] - agn) if o["oracle_leads"] else None
        worst_scene, worst = min(r["known"].items(), key=lambda kv: kv[1]["ci95"][1])
        drop = r["old_scene_top1"]["before"] - r["old_scene_top1"]["after"]
        beats = r["vs_fallback"]["ci95"][0] > 0 and r["vs_x_adapter"]["ci95"][0] > 0
        trained = bool(accepted) and all(i["adopted"] == "trained" for i in accepted)
        known_ok = all(g["ci95"][1] >= 0 for g in r["known"].values())
        ok = beats and trained and rec is not None and rec >= 0.6 and known_ok and drop <= 0.02
        met += ok
        gate = ("accepted, " + kept_label(j) if accepted else "rejected") + (
            f" ({len(accepted)} of {len(jobs)} jobs accepted)" if len(jobs) > 1 else "")
        print(f"| {scene} | {gate} | {r['map50']:.3f} | {_g(r['vs_fallback'])} | {_g(r['vs_x_adapter'])} | "
              f"{'-' if rec is None else f'{rec:.2f}'} ({o['oracle_adaptive']:.3f}; agnostic here {agn:.3f}, "
              f"there {o['agnostic']:.3f}) | {worst_scene} {_g(worst)} | {r['old_scene_top1']['before']:.3f} -> "
              f"{r['old_scene_top1']['after']:.3f} | {j['seconds']:.0f} | {'yes' if ok else 'no'} |")
    print(f"\nScenes meeting all five: {met} of {len(SCENES)} (the issue asks 3).")


if __name__ == "__main__":
    main()
