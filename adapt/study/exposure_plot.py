"""The learning curve's figure (PNG) and table (markdown) from one or more curve results."""
from __future__ import annotations

from pathlib import Path


def kept_label(job: dict) -> str:
    """What a job row's job left in the bank, in words (its ``kept``, ``adopted`` and ``accepted``):
    a plain copy the gate kept is no trained module; a copy of a set carrying the normalisation
    the job trained is one (docs/results/exposure.md)."""
    if not job.get("accepted"):
        return "rejected"
    if job.get("adopted", "trained") != "trained":
        return f"kept a copy of {job['adopted']}"
    kept = job.get("kept", "trained")
    if kept == "trained":
        return "kept the trained module"
    if kept == "x-passthrough":  # adapt.job.run.X_ONLY: a fresh set, not one of the bank's
        return "kept thermal alone with its own trained normalisation"
    return f"kept {kept}'s set with its own trained normalisation"


def _rows(runs: list[dict]) -> list[dict]:
    return sorted((r for run in runs for r in run["rows"]), key=lambda r: (_name(r), r["exposure"]))


def _name(row: dict) -> str:
    """The variant, with its label arm when that is not ground truth."""
    arm = row.get("labels", "gt")
    return row["variant"] if arm == "gt" else f"{row['variant']}, {arm}-labels"


def _fallback(base: dict) -> str:
    return [k for k in base if k not in ("x", "rgb", "x-adapter", "late")][0]


def figure(runs: list[dict], out: Path) -> Path:
    """One line per variant (mAP@0.5 with its 95 % interval against frames seen), the stack's
    fallback, x-adapter and x as grey rules."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, base, scene, stack = _rows(runs), runs[0]["base"], runs[0]["scene"], runs[0]["stack"]
    fallback = _fallback(base)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in dict.fromkeys(_name(r) for r in rows):
        rs = [r for r in rows if _name(r) == name]
        ax.errorbar([r["exposure"] for r in rs], [r["map50"] for r in rs],
                    yerr=[[r["map50"] - r["ci95"][0] for r in rs], [r["ci95"][1] - r["map50"] for r in rs]],
                    marker="o", capsize=3, label=name, alpha=0.85)
    for key, style in ((fallback, "--"), ("x-adapter", ":"), ("x", "-."), ("late", (0, (1, 3)))):
        if key in base:  # files from before the late mode have no late rule
            ax.axhline(base[key], color="grey", linestyle=style, linewidth=1, label=f"base {key} {base[key]:.3f}")
    ax.set_xscale("log")
    ax.set_xlabel(f"frames seen in {scene} (drives of 150 frames at 2.5 fps)")
    ax.set_ylabel(f"{scene} {runs[0].get('split', 'test')} stills mAP@0.5 (95 % bootstrap)")
    ax.set_title(f"{stack}: one module per variant, fitted on the buffer")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _gain(g: dict | None) -> str:
    if not g:
        return "-"
    ci = g.get("ci95")
    s = f"{g['delta']:+.3f}" + (f" [{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else "")
    return f"**{s}**" if ci and ci[0] > 0 else s  # bold: beyond the interval


def table(runs: list[dict]) -> str:
    """The markdown table: a row per (exposure, variant)."""
    base, scene = runs[0]["base"], runs[0]["scene"]
    fallback = _fallback(base)
    split = runs[0].get("split", "test")
    lines = [f"| frames seen | drives | buffer train + val | variant | scored mode | {scene} {split} mAP@0.5 | "
             f"minus {fallback}, paired | minus x-adapter, paired | x alone | parameters (% of stack) | fit seconds |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(_rows(runs), key=lambda r: (r["exposure"], _name(r))):
        x = "-" if r["x_alone"] is None else f"{r['x_alone']:.3f}"
        params = "-" if r["params"] is None else f"{r['params']} ({r['params_pct']:.2f} %)"
        lines.append(f"| {r['exposure']} | {r['drives']} | {r['train']} + {r['val']} | {_name(r)} | {r['mode']} | "
                     f"{r['map50']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] | {_gain(r['vs_fallback'])} | "
                     f"{_gain(r['vs_x_adapter'])} | {x} | {params} | "
                     f"{r.get('seconds', r.get('job', {}).get('seconds', '-'))} |")
    jobs = [r for r in _rows(runs) if r["variant"] == "job"]
    if jobs:
        lines += ["", f"The job rows' adapted bank (mode adaptive, routed by its grown classifier) against the stack it "
                  f"started from, on every scene's {split} stills:", "",
                  "| frames seen | job | kept | minus the stack's adaptive on " + scene + " | known scenes: minus the "
                  "stack's adaptive, paired | old-scene classifier top-1 before -> after | stills routed to |",
                  "|---|---|---|---|---|---|---|"]
        for r in jobs:
            j, top = r["job"], r["old_scene_top1"]
            known = "; ".join(f"{s} {_gain(g)}" for s, g in r["known"].items())
            routed = ", ".join(f"{k} {v}" for k, v in (r.get("routing") or {}).items())
            verdict = "accepted" if j["accepted"] else "rejected" if j["accepted"] is not None else j["status"]
            kept = "-" if not j["accepted"] else kept_label(j).removeprefix("kept ")
            lines.append(f"| {r['exposure']} | {verdict} | {kept} | "
                         f"{_gain(r['vs_before'])} | {known} | {top['before']} -> {top['after']} | {routed} |")
    return "\n".join(lines) + "\n"
