"""Recovery of the learning curve's rows against the all-scene oracle:
(module - agnostic) / (oracle adaptive - agnostic) on each hidden scene's test stills, the oracle
gap with its paired interval (a recovery is reported only where the oracle leads beyond it, as
`rgbx loso` does).

    OMP_NUM_THREADS=1 python docs/results/exposure/recovery.py ORACLE_MODELS_DIR W [--out recovery.json]

ORACLE_MODELS_DIR: the demo-oracle stack (`rgbx zoo train demo-oracle --into OUT` writes
OUT/demo-oracle); W: a work folder (the plan's world is rendered there). Reads the rows in
docs/results/exposure/exposure-SCENE.json and, for night, c.json and d.json (the curve script's).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from adapt import zoo
from adapt.study.loso import recovery
from adapt.study.stages import agent_config, plan_world
from detector.checkpoint import load_models
from detector.data import prepare
from detector.evaluate import evaluate, format_gain, paired_gain, paired_verdict
from scenarios.loso import get_plan

HERE = Path(__file__).resolve().parent
ROWS = {"night": ["c.json", "d.json", "exposure-night-pseudo.json"], "snow": ["exposure-snow.json"],
        "day": ["exposure-day.json", "exposure-day-pseudo.json"], "fog": ["exposure-fog.json"],
        "overcast": ["exposure-overcast.json"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("oracle", type=Path)
    ap.add_argument("work", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    plan = get_plan("demo")
    world = plan_world(plan, a.work / "world")
    oracle = load_models(a.oracle, "cpu").eval()
    conf = agent_config(plan, "gt").min_confidence
    out = {"oracle": str(a.oracle), "scenes": {}}
    print("| scene | oracle adaptive | agnostic | oracle gap, paired | rows: frames, labels, variant: gain over agnostic -> recovery |")
    print("|---|---|---|---|---|")
    for scene, files in ROWS.items():
        name = zoo.stack_name("demo", scene)
        base = load_models(zoo.materialize(name, a.work / "stacks" / name), "cpu").eval()
        ps = prepare(world, world.indices(scenes={scene}, split="test"), base.image_size)
        ev_o = evaluate(oracle, world, modes=["adaptive"], prepared=ps, min_confidence=conf)
        ev_b = evaluate(base, world, modes=["agnostic"], prepared=ps)
        o, b = ev_o["map50"]["adaptive"][scene], ev_b["map50"]["agnostic"][scene]
        gap = paired_gain(ev_o, "adaptive", ev_b, "agnostic", scene)
        leads = paired_verdict(gap) == "higher"
        rows = []
        for f in files:
            for r in json.loads((HERE / f).read_text())["rows"]:
                if r["variant"] != "x-bn+set":
                    continue
                rec = recovery(r["map50"], b, o) if leads else None
                rows.append({"exposure": r["exposure"], "labels": r.get("labels", "gt"), "variant": r["variant"],
                             "map50": r["map50"], "vs_fallback": r["vs_fallback"], "recovery": rec})
        out["scenes"][scene] = {"oracle_adaptive": round(o, 4), "agnostic": round(b, 4), "oracle_gap": gap,
                                "oracle_leads": leads, "rows": rows}
        cells = "; ".join(f"{r['exposure']} {r['labels']}: {format_gain(r['vs_fallback'])} -> "
                          f"{'-' if r['recovery'] is None else format(r['recovery'], '.2f')}" for r in rows)
        print(f"| {scene} | {o:.3f} | {b:.3f} | {format_gain(gap)} | {cells} |", flush=True)
    if a.out:
        a.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
