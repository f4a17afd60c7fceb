"""The job's gate as a pure function: held-out scores in, a decision out (what gate.json holds).

A new set must beat what the agent does for its scene without it: the fallback, the unknown-scene
set the frames were detected with while unknown, and for a refinement the scene's current
version; each win is the lower end of a paired bootstrap interval above the margin (or point
values when no level is set). A trained set that does not win need not cost the scene its entry:
if the unknown-scene set beats the other rivals, a copy of it is kept instead (not on
pseudo-labels: they are that set's own detections, so it would win by construction). The old
scenes' classifier top-1 may drop at most ``max_cls_drop``."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from detector.coco import paired_interval

Scored = tuple[float, list]  # (mAP@0.5, its values on the paired bootstrap draws)


@dataclass(frozen=True)
class GateRules:
    level: float | None = 0.95  # None: point values compared, no interval
    margin: float = 0.0
    max_cls_drop: float = 0.02
    adopt_unknown_set: bool = True
    labels: str = "gt"


@dataclass(frozen=True)
class GateScores:
    """Held-out scores of the new set and its rivals (None: that rival is absent), with the
    rivals' names for the reasons, and the old-scene classifier's top-1 drop."""
    new: Scored
    fallback: Scored
    fallback_name: str
    cls_drop: float
    unknown: Scored | None = None
    unknown_name: str | None = None
    current: Scored | None = None
    current_name: str | None = None
    draws: int = 0


@dataclass
class GateDecision:
    map50_new: float
    map50_fallback: float
    map50_unknown_set: float | None
    map50_current: float | None
    unknown_set: str | None
    cls_drop: float
    level: float | None
    draws: int
    ci_new: dict = field(default_factory=dict)
    ci_unknown_set: dict = field(default_factory=dict)
    adopted: str = "trained"
    map50_adopted: float = 0.0
    accepted: bool = False
    reasons: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def _beats(a: Scored, b: Scored, rules: GateRules) -> tuple[bool, list | None]:
    """a wins over b: by the lower end of their paired interval (None: point values)."""
    (va, da), (vb, db) = a, b
    if rules.level is None:
        return va > vb + rules.margin, None
    ci = paired_interval(da, db, rules.level)
    return ci is not None and ci[0] > rules.margin, None if ci is None else [round(c, 4) for c in ci]


def decide(s: GateScores, rules: GateRules) -> GateDecision:
    """The gate's verdict on scores ``s`` under ``rules``."""
    rivals = {"fallback": (f"the fallback {s.fallback_name}", s.fallback)}
    if s.unknown is not None:
        rivals["unknown_set"] = (f"the unknown-scene set {s.unknown_name}", s.unknown)
    if s.current is not None:
        rivals["current"] = (f"the current {s.current_name}", s.current)
    wins = {k: _beats(s.new, sc, rules) for k, (_, sc) in rivals.items()}
    adopt_wins = ({k: _beats(s.unknown, sc, rules) for k, (_, sc) in rivals.items() if k != "unknown_set"}
                  if s.unknown is not None else {})
    may_adopt = rules.adopt_unknown_set and rules.labels != "pseudo" and s.unknown is not None
    # a tie between the new set and the unknown-scene set keeps the set the agent already used
    lost_new = not all(w for w, _ in wins.values()) if rules.level is not None else (
        s.unknown is not None and s.unknown[0] > s.new[0])
    adopt = may_adopt and lost_new and all(w for w, _ in adopt_wins.values())
    at = "" if rules.level is None else f" at {rules.level:.0%}"

    def lost(results: dict, head: str, diff: str) -> list[str]:
        return [f"{head} does not beat {who}'s {sc[0]:.3f}{at}"
                + ("" if results[k][1] is None else f" ({diff}: {results[k][1][0]:+.3f} .. {results[k][1][1]:+.3f})")
                for k, (who, sc) in rivals.items() if k in results and not results[k][0]]

    reasons = [] if adopt else lost(wins, f"held-out mAP@0.5 {s.new[0]:.3f}", "new - it")
    if reasons and may_adopt and rules.level is not None:
        reasons += lost(adopt_wins, f"no copy of {s.unknown_name}: it", "it - that")
    if s.cls_drop > rules.max_cls_drop:
        reasons.append(f"old-scene classifier top-1 drops {s.cls_drop:.3f} (> {rules.max_cls_drop})")
    unk = None if s.unknown is None else s.unknown[0]
    return GateDecision(
        map50_new=s.new[0], map50_fallback=s.fallback[0], map50_unknown_set=unk,
        map50_current=None if s.current is None else s.current[0],
        unknown_set=s.unknown_name if s.unknown is not None else None, cls_drop=s.cls_drop,
        level=rules.level, draws=s.draws, ci_new={k: ci for k, (_, ci) in wins.items()},
        ci_unknown_set={k: ci for k, (_, ci) in adopt_wins.items()},
        adopted=s.unknown_name if adopt else "trained", map50_adopted=unk if adopt else s.new[0],
        accepted=not reasons, reasons=reasons)
