"""The learning-curve figure and table from curve.py's JSON outputs (one or more files, merged).

    python docs/results/exposure/plot.py OUT.png A.json [B.json ...] > table.md
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

if len(sys.argv) < 3:
    sys.exit(__doc__.split("\n\n")[1])
out, files = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
runs = [json.loads(p.read_text()) for p in files]
rows = sorted((r for run in runs for r in run["rows"]), key=lambda r: (r["variant"], r["exposure"]))
base, scene, stack = runs[0]["base"], runs[0]["scene"], runs[0]["stack"]
fallback = [k for k in base if k not in ("x", "x-adapter")][0]

fig, ax = plt.subplots(figsize=(7, 4.5))
for name in dict.fromkeys(r["variant"] for r in rows):
    rs = [r for r in rows if r["variant"] == name]
    xs = [r["exposure"] for r in rs]
    ys = [r["map50"] for r in rs]
    lo = [r["map50"] - r["ci95"][0] for r in rs]
    hi = [r["ci95"][1] - r["map50"] for r in rs]
    ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=name, alpha=0.85)
for key, style in ((fallback, "--"), ("x-adapter", ":"), ("x", "-.")):
    ax.axhline(base[key], color="grey", linestyle=style, linewidth=1, label=f"base {key} {base[key]:.3f}")
ax.set_xscale("log")
ax.set_xlabel(f"frames seen in {scene} (drives of 150 frames at 2.5 fps)")
ax.set_ylabel(f"{scene} test stills mAP@0.5 (95 % bootstrap)")
ax.set_title(f"{stack}: one module per variant, fitted on the buffer")
ax.legend(fontsize=7, ncol=2)
fig.tight_layout()
fig.savefig(out, dpi=110)

print(f"| frames seen | drives | buffer train + val | variant | scored mode | {scene} test mAP@0.5 | minus {fallback}, paired "
      "| minus x-adapter, paired | x alone | parameters (% of stack) | fit seconds |")
print("|---|---|---|---|---|---|---|---|---|---|---|")


def gain(g):
    if not g:
        return "-"
    ci = g.get("ci95")
    s = f"{g['delta']:+.3f}" + (f" [{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else "")
    return f"**{s}**" if ci and ci[0] > 0 else s


for r in sorted(rows, key=lambda r: (r["exposure"], r["variant"])):
    print(f"| {r['exposure']} | {r['drives']} | {r['train']} + {r['val']} | {r['variant']} | {r['mode']} | {r['map50']:.3f} "
          f"[{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] | {gain(r['vs_fallback'])} | {gain(r['vs_x_adapter'])} | "
          f"{r['x_alone']:.3f} | {r['params']} ({r['params_pct']:.2f} %) | {r.get('seconds', '-')} |")
