"""Tables (report.md) and figures (PNG, matplotlib Agg) of a leave-one-scene-out study.

Every mAP@0.5 carries its bootstrap 95 % interval over test images; a gap whose other value lies
inside an interval is called a tie, never a win. Goals come from the LOSO issue and are judged
on the test split, which no stage tunes on.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from detector.evaluate import format_gain, paired_verdict

# the goals table's note for a null recovery, by the arm's recovery_null (adapt/study/loso.py RECOVERY_NULL)
NULL_REASONS = {"no_oracle_gap": "recovery undefined (the oracle does not beat the baseline agnostic beyond its paired interval)",
                "nothing_adapted": "nothing adapted (no set joined the bank): the model is the baseline's"}


def recovery_null_of(entry: dict) -> str:
    """Why an arm's (or run's) recovery is null; results written before ``recovery_null`` existed
    had only the oracle-gap reason."""
    return entry.get("recovery_null") or "no_oracle_gap"

MODEL_ROWS = ("rgb", "x", "x-adapter", "agnostic", "adaptive")


def fmt(v, ci=None) -> str:
    if v is None:
        return "-"
    s = f"{v:.3f}"
    return s + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def compare(a, ci_a, b, ci_b) -> str:
    """'higher' / 'lower' / 'tie' of a against b (tie: either value inside the other's interval)."""
    if a is None or b is None:
        return "n/a"
    inside = (ci_a is not None and ci_a[0] <= b <= ci_a[1]) or (ci_b is not None and ci_b[0] <= a <= ci_b[1])
    if inside:
        return "tie"
    return "higher" if a > b else "lower"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


# ------------------------------------------------------------------------------------ tables
def method_table(results: dict, h: str) -> list[str]:
    """Method x scene mAP@0.5 (as the paper's table), for the study hiding ``h``."""
    run = results["runs"][h]
    scenes = list(results["plan"]["scenes"]) + ["all"]
    rows = []
    base, oracle = run["baseline_per_scene"], results["oracle"]
    for m in MODEL_ROWS:
        if m in base["map50"]:
            rows.append([f"baseline {m}"] + [fmt(base["map50"][m].get(s), base["ci95_map50"][m].get(s)) for s in scenes])
    for arm, e in run["arms"].items():
        rows.append([f"adapted ({arm} labels)"] + [fmt(e["forgetting"]["after"].get(s), e["forgetting"]["ci95_after"].get(s))
                                                   for s in scenes])
    for m in ("agnostic", "adaptive"):
        rows.append([f"oracle {m}"] + [fmt(oracle["map50"][m].get(s), oracle["ci95_map50"][m].get(s)) for s in scenes])
    return _table(["model (hidden: " + h + ")"] + [s + (" (hidden)" if s == h else "") for s in scenes], rows)


def unknown_table(results: dict) -> list[str]:
    """The paper's unknown-scenes table: rows before / after / oracle; per hidden scene the
    excluded scene and all scenes."""
    hs = results["hidden"]
    header = ["model"] + [c for h in hs for c in (f"{h} (excluded)", f"all ({h} excluded)")]
    runs = results["runs"]

    def pair(src: dict) -> list[str]:
        return [fmt(src["map50_hidden"], src["ci95_hidden"]), fmt(src["map50_all"], src["ci95_all"])]

    rows = [["before: baseline agnostic"] + [c for h in hs for c in pair(runs[h]["baseline"]["agnostic"])],
            ["before: baseline adaptive"] + [c for h in hs for c in pair(runs[h]["baseline"]["adaptive"])]]
    rows += [[f"after: adapted ({arm})"] + [c for h in hs for c in pair(runs[h]["arms"][arm])]
             for arm in results["label_arms"]]
    rows.append(["oracle adaptive"] + [c for h in hs for c in pair(runs[h]["oracle"]["adaptive"])])

    for arm in results["label_arms"]:
        p = [(runs[h]["arms"][arm].get("paired") or {}) for h in hs]
        rows.append([f"gain ({arm}): after - baseline agnostic / adaptive, paired"] +
                    [c for q in p for c in (format_gain(q.get("hidden_vs_baseline_agnostic")),
                                             format_gain(q.get("all_vs_baseline_adaptive")))])
    return _table(header, rows)


def novelty_table(results: dict) -> list[str]:
    rows = []
    for h in results["hidden"]:
        for name, v in results["runs"][h]["novelty"]["scores"].items():
            mark = " (default)" if name == results["novelty_score"] else ""
            rows.append([h, name + mark, fmt(v["auroc"]), fmt(v["fpr95"])])
    return _table(["hidden scene", "score", "AUROC", "FPR@95TPR"], rows)


def forgetting_table(results: dict, h: str, arm: str) -> list[str]:
    e = results["runs"][h]["arms"][arm]
    scenes = [s for s in results["plan"]["scenes"]]
    f = e["forgetting"]
    rows = [["before (baseline adaptive)"] + [fmt(f["before"].get(s), f["ci95_before"].get(s)) for s in scenes],
            [f"after ({arm})"] + [fmt(f["after"].get(s), f["ci95_after"].get(s)) for s in scenes],
            ["after - before"] + [("-" if f["after"].get(s) is None or f["before"].get(s) is None else
                                   f"{f['after'][s] - f['before'][s]:+.3f} "
                                   f"({compare(f['after'][s], f['ci95_after'].get(s), f['before'][s], f['ci95_before'].get(s))})")
                                  for s in scenes]]
    return _table(["model"] + [s + (" (hidden)" if s == h else "") for s in scenes], rows)


def adaptation_table(results: dict) -> list[str]:
    rows = []
    for h in results["hidden"]:
        for arm, e in results["runs"][h]["arms"].items():
            lab = e["labels"] or {}
            rows.append([h, arm, str(e["candidates_hidden"]), str(e["candidates_known"]), str(e["frames_buffered"]),
                         f"{lab.get('frames')} frames / {lab.get('boxes')} boxes", fmt(e["adapt_seconds"]),
                         str(e["job_status"]), ", ".join(e["new_sets"]) or "-", fmt(e["routing_hidden_to_new"]),
                         fmt(e["old_scene_cls_acc"]["before"]) + " -> " + fmt(e["old_scene_cls_acc"]["after"]),
                         fmt(e["backward_transfer"])])
    return _table(["hidden", "labels", "candidates (hidden seg.)", "candidates (known seg.)", "frames buffered",
                   "labels used", "adapt s", "job", "new set", "hidden test frames routed to new set",
                   "old-scene classifier top-1 before -> after", "backward transfer (old-scene mAP)"], rows)


def on_road_table(results: dict) -> list[str]:
    rows = []
    for h in results["hidden"]:
        for arm, e in results["runs"][h]["arms"].items():
            road = e.get("drive_map50") or {}
            if road:
                rows.append([h, arm] + [fmt((road.get(k) or {}).get("map50"), (road.get(k) or {}).get("ci95"))
                                        + f" ({(road.get(k) or {}).get('frames', 0)} frames)" for k in (h, "all")])
    return _table(["hidden", "labels", "hidden-scene drive frames", "all drive frames"], rows) if rows else []


def pseudo_quality_table(results: dict) -> list[str]:
    """Pseudo-labels of the buffered frames scored against the drive's own ground truth, per
    score threshold: the evidence for the job's ``pseudo_threshold`` default."""
    rows = []
    for h in results["hidden"]:
        e = results["runs"][h]["arms"].get("pseudo")
        q = ((e or {}).get("labels") or {}).get("pseudo_quality")
        for t, v in (q or {}).items():
            rows.append([h, t, fmt(v["precision"]), fmt(v["recall"]), str(v["boxes"])])
    if not rows:
        return []
    return _table(["hidden", "score threshold", "precision", "recall", "boxes kept"], rows)


def goals(results: dict) -> list[dict]:
    """The issue's goals per hidden scene and arm: value, target, met, by how much."""
    out = []
    for h in results["hidden"]:
        run = results["runs"][h]
        nov = run["novelty"]
        out.append({"hidden": h, "goal": "novelty AUROC >= 0.95", "value": nov["auroc"],
                    "met": nov["auroc"] >= 0.95, "by": round(nov["auroc"] - 0.95, 4)})
        out.append({"hidden": h, "goal": "novelty FPR@95TPR <= 0.10", "value": nov["fpr95"],
                    "met": nov["fpr95"] <= 0.10, "by": round(0.10 - nov["fpr95"], 4)})
        for arm, e in run["arms"].items():
            target = 0.9 if arm == "gt" else 0.5
            r = e["recovery"]
            out.append({"hidden": h, "arm": arm, "goal": f"recovery >= {target}", "value": r,
                        "met": None if r is None else r >= target, "by": None if r is None else round(r - target, 4),
                        "note": None if r is not None else NULL_REASONS.get(recovery_null_of(e))})
            paired = e.get("paired") or {}
            for ref, goal, pkey in ((run["baseline"]["adaptive"], "all-scene mAP after >= baseline adaptive",
                                     "all_vs_baseline_adaptive"),
                                    (run["oracle"]["adaptive"], "all-scene mAP after close to the oracle (tie or higher)",
                                     "all_vs_oracle_adaptive")):
                rel = paired_verdict(paired.get(pkey)) or \
                    compare(e["map50_all"], e["ci95_all"], ref["map50_all"], ref["ci95_all"])
                out.append({"hidden": h, "arm": arm, "goal": goal, "value": e["map50_all"],
                            "met": rel in ("higher", "tie"), "note": rel,
                            "by": None if e["map50_all"] is None else round(e["map50_all"] - ref["map50_all"], 4)})
            c = e["old_scene_cls_acc"]
            drop = None if c["before"] is None or c["after"] is None else round(c["before"] - c["after"], 4)
            out.append({"hidden": h, "arm": arm, "goal": "old-scene classifier drop <= 0.02", "value": drop,
                        "met": None if drop is None else drop <= 0.02, "by": None if drop is None else round(0.02 - drop, 4)})
    return out


# ----------------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_bars(results: dict, path: Path) -> None:
    """Before / after / oracle mAP@0.5 per hidden scene, on the hidden scene and on all scenes."""
    plt = _plt()
    hs = results["hidden"]
    series = [("baseline agnostic", lambda r: r["baseline"]["agnostic"]),
              ("baseline adaptive", lambda r: r["baseline"]["adaptive"])]
    for arm in results["label_arms"]:
        series.append((f"adapted ({arm})", lambda r, a=arm: r["arms"][a]))
    series.append(("oracle adaptive", lambda r: r["oracle"]["adaptive"]))
    fig, axes = plt.subplots(1, 2, figsize=(4 + 2.2 * len(hs), 3.6), sharey=True)
    width = 0.8 / len(series)
    for ax, (key, ci_key, title) in zip(axes, (("map50_hidden", "ci95_hidden", "the hidden scene"),
                                                ("map50_all", "ci95_all", "all scenes"))):
        for k, (label, get) in enumerate(series):
            vals = [get(results["runs"][h]).get(key) or 0.0 for h in hs]
            cis = [get(results["runs"][h]).get(ci_key) for h in hs]
            err = np.array([[v - c[0], c[1] - v] if c else [0, 0] for v, c in zip(vals, cis)]).T.clip(min=0)
            ax.bar(np.arange(len(hs)) + (k - (len(series) - 1) / 2) * width, vals, width, yerr=err, capsize=2,
                   label=label)
        ax.set_xticks(range(len(hs)), hs)
        ax.set_title(f"mAP@0.5 on {title}")
        ax.set_xlabel("hidden scene")
    axes[0].set_ylabel("mAP@0.5 (95% bootstrap CI)")
    axes[1].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"LOSO, plan {results['plan']['name']}, {results['protocol']} protocol, "
                 f"{results['seeds']['count']} seed(s)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_novelty(results: dict, h: str, arm: str, path: Path) -> None:
    """Novelty score along the drive with the threshold, the unknown state and the segments."""
    plt = _plt()
    e = results["runs"][h]["arms"][arm]
    tr = e["trace"]
    idx = np.asarray(tr["index"], float)
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(idx, tr["novelty"], lw=0.7, color="0.6", label="score")
    ax.plot(idx, tr["smoothed"], lw=1.3, color="C0", label="smoothed score")
    ax.step(idx, tr["threshold"], where="post", color="C3", lw=1.0, ls="--", label="threshold")
    unknown = np.asarray([s == "unknown" for s in tr["state"]])
    lo, hi = ax.get_ylim()
    ax.fill_between(idx, lo, hi, where=unknown, color="C1", alpha=0.15, step="mid", label="state unknown")
    for seg in e["drive"]["segments"]:
        ax.axvline(seg["start"], color="k", lw=0.6)
        ax.text(seg["start"] + 1, hi, seg["scene"] + (" (hidden)" if seg["hidden"] else ""), va="top", fontsize=8)
    for i, ev in zip(tr["index"], tr["event"]):
        if ev == "enter":
            ax.axvline(i, color="C1", lw=1.0, ls=":")
    ax.set_ylim(lo, hi)
    ax.set_xlabel("drive frame")
    ax.set_ylabel(f"novelty ({results['novelty_score']}, higher = more novel)")
    ax.set_title(f"hidden {h}, {arm} labels: the threshold changes when the adapted monitor loads", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_attention(results: dict, h: str, arm: str, path: Path) -> None:
    """Per-scene channel attention (level mean over test frames of the scene, normalised by its
    maximum): RGB channels and X channels in two colours, the new set next to the old sets."""
    plt = _plt()
    att = results["runs"][h]["arms"][arm]["attention"]
    if not att:
        return
    fig, axes = plt.subplots(len(att), 1, figsize=(8, 1.4 * len(att) + 0.6), sharex=True, squeeze=False)
    for ax, (name, a) in zip(axes[:, 0], att.items()):
        w = np.asarray(a["mean"]).mean(axis=0)
        w = w / max(float(w.max()), 1e-9)
        c = len(w) // 2
        ax.bar(np.arange(c), w[:c], color="C3", width=1.0, label="RGB channels")
        ax.bar(np.arange(c, 2 * c), w[c:], color="C0", width=1.0, label="X channels")
        ax.set_ylabel(f"{name}\n({a['scene']})", fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.text(0.99, 0.9, f"RGB {w[:c].mean():.2f} / X {w[c:].mean():.2f}", transform=ax.transAxes, ha="right",
                va="top", fontsize=7)
    axes[0, 0].legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("channel (concatenated RGB | X features, mean over BiFPN levels)")
    fig.suptitle(f"channel attention per set on its scene's test frames (hidden {h}, {arm} labels)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------ report
def write_report(results: dict, out: Path) -> list[Path]:
    """report.md and the figures; returns the files written."""
    out = Path(out)
    files = [out / "map50_bars.png"]
    plot_bars(results, files[0])
    for h in results["hidden"]:
        for arm in results["label_arms"]:
            for kind, fn in (("novelty", plot_novelty), ("attention", plot_attention)):
                p = out / f"{kind}_{h}_{arm}.png"
                fn(results, h, arm, p)
                if p.exists():
                    files.append(p)
    plan = results["plan"]
    lines = [f"# Leave-one-scene-out: plan `{plan['name']}`", "",
             f"**Protocol: {results['protocol']}** — {results['protocol_means']}.", "",
             f"Scenes {', '.join(plan['scenes'])}; hidden in turn: {', '.join(results['hidden'])}; "
             f"{plan['per_scene']} stills per scene (splits {plan['splits']}), {plan['size']} px, X = {plan['modality']}, "
             f"detector preset `{plan['preset']}`; label arms: {', '.join(results['label_arms'])}.",
             "Base stacks: " + ", ".join(f"{k} {'trained here' if v == 'trained' else 'from the zoo (' + v + ')'}"
                                         for k, v in results.get("stacks", {}).items()) + ".",
             f"Seeds: world {results['seeds']['world']}, drive {results['seeds']['drive']} (the drive's frames are "
             f"never test frames), adaptation {results['seeds']['adaptation']}, bootstrap {results['seeds']['bootstrap']}; "
             f"{results['seeds']['count']} seed(s) per figure. mAP@0.5 on the **test split** with a 95 % bootstrap "
             "interval over images in brackets; gaps with a value inside the other's interval are ties. "
             f"Routing: a scene set only at classifier confidence >= {results['min_confidence']}, else the fallback.",
             "", "## Unknown scenes (one scene excluded from training, then adapted)", ""]
    lines += unknown_table(results)
    lines += ["", "![before/after/oracle](map50_bars.png)", "", "## Method x scene mAP@0.5", ""]
    for h in results["hidden"]:
        lines += method_table(results, h) + [""]
    lines += ["## Novelty of the hidden scene (test split, hidden vs known scenes)", ""]
    lines += novelty_table(results)
    lines += [""] + [f"![novelty {h} {a}](novelty_{h}_{a}.png)" for h in results["hidden"] for a in results["label_arms"]]
    lines += ["", "## Adaptation", ""] + adaptation_table(results)
    lines += ["", "Recovery = (after - baseline agnostic) / (oracle adaptive - baseline agnostic) on the hidden scene; "
              "null when the denominator is <= 0 or the oracle's gap is inside its paired interval (nothing to recover), "
              "or when no set joined the bank (the model is the baseline's; its own routing is not recovery).", ""]
    rows = [[h, a, fmt(results["runs"][h]["arms"][a]["recovery"])] for h in results["hidden"] for a in results["label_arms"]]
    lines += _table(["hidden", "labels", "recovery"], rows)
    road = on_road_table(results)
    if road:
        lines += ["", "What the agent detected on the road (mAP@0.5 of the detections it logged while driving, "
                  "against the drive's ground truth; the hidden segment's frames include those the job trained on, "
                  f"so this is not a held-out figure; unknown frames used `{results['plan'].get('unknown_set') or 'the fallback'}`):",
                  ""] + road
    pq = pseudo_quality_table(results)
    if pq:
        lines += ["", "Pseudo-labels of the buffered frames against the drive's ground truth (IoU 0.5, same class, "
                  "after the temporal-stability filter):", ""] + pq
    lines += ["", "## Forgetting (per-scene mAP@0.5 before / after adaptation)", ""]
    for h in results["hidden"]:
        for a in results["label_arms"]:
            lines += forgetting_table(results, h, a)
            lines += ["", f"Backward transfer on old scenes (mean after - before): "
                          f"{fmt(results['runs'][h]['arms'][a]['backward_transfer'])}", ""]
    lines += ["## Channel attention", ""] + [f"![attention {h} {a}](attention_{h}_{a}.png)"
                                             for h in results["hidden"] for a in results["label_arms"]]
    lines += ["", "## Goals of the issue (judged on the test split; nothing was tuned on it)", ""]
    rows = [[g["hidden"], g.get("arm", "-"), g["goal"], fmt(g["value"]),
             {True: "met", False: "**missed**", None: "n/a"}[g["met"]],
             "-" if g["by"] is None else f"{g['by']:+.3f}", g.get("note") or ""] for g in goals(results)]
    lines += _table(["hidden", "labels", "goal", "value", "status", "margin", "note"], rows)
    secs = results.get("seconds_first_run") or results["seconds"]
    lines += ["", "Stage seconds (when each stage was computed; a rerun reuses them): "
              + ", ".join(f"{k} {v:.0f}" for k, v in secs.items()), ""]
    (out / "report.md").write_text("\n".join(lines))
    return [out / "report.md"] + files
