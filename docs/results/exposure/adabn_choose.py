"""The fixed AdaBN prior chosen on validation: rank every (branches, alpha, mode) of the val grids
(adabn_grid.py --split val, one JSON per hidden scene) by its mean gain over the fallback across
the scenes, and print the ranking; the first line is the setting scored once on the test stills.

    python docs/results/exposure/adabn_choose.py DIR [--top N]

Only settings measured in every scene are ranked (x+head was stopped after night and overcast).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

SCENES = ("night", "snow", "day", "fog", "overcast")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--top", type=int, default=10)
    a = ap.parse_args()
    gains: dict[tuple, dict[str, float]] = {}
    for s in SCENES:
        for r in json.loads((a.dir / f"adabn-{s}-val.json").read_text())["rows"]:
            gains.setdefault((r["branches"], r["alpha"], r["mode"]), {})[s] = r["vs_fallback"]["delta"]
    ranked = sorted(((sum(g.values()) / len(SCENES), k, g) for k, g in gains.items() if len(g) == len(SCENES)),
                    key=lambda t: -t[0])
    print("| branches | alpha | mode | mean gain over the fallback (val) | " + " | ".join(SCENES) + " |")
    print("|---|---|---|---|" + "---|" * len(SCENES))
    for mean, (br, al, md), g in ranked[:a.top]:
        print(f"| {br} | {al} | {md} | {mean:+.3f} | " + " | ".join(f"{g[s]:+.3f}" for s in SCENES) + " |")


if __name__ == "__main__":
    main()
