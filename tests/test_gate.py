"""The gate's rules, table-driven on made-up scores (no job, no model): adapt.job.gate.decide."""
from __future__ import annotations

import pytest

from adapt.job.gate import GateRules, GateScores, decide


def scored(value: float, spread: float = 0.0, n: int = 50) -> tuple[float, list]:
    """A score whose bootstrap draws sit at value + a shared, seeded jitter (paired with every
    other scored() of the same n: the difference of two is exactly their value gap, +- spread)."""
    jitter = [((k * 37) % 11 - 5) / 50 for k in range(n)]
    return value, [value + j + (spread if k % 2 else -spread) for k, j in enumerate(jitter)]


def case(new, fb, unk=None, cur=None, drop=0.0, **rules):
    s = GateScores(new=scored(*new), fallback=scored(*fb), fallback_name="agnostic", cls_drop=drop,
                   unknown=None if unk is None else scored(*unk), unknown_name=None if unk is None else "x-adapter",
                   current=None if cur is None else scored(*cur), current_name=None if cur is None else "fog",
                   draws=50)
    return decide(s, GateRules(**rules))


# (name, new, fallback, unknown, current, cls drop, rules, accepted, adopted, reason fragment)
TABLE = [
    ("clear win over the fallback", (0.6,), (0.5,), None, None, 0.0, {}, True, "trained", None),
    ("a tie with the fallback is a loss", (0.5, 0.05), (0.5,), None, None, 0.0, {}, False, "trained",
     "does not beat the fallback agnostic"),
    ("must also beat the unknown-scene set", (0.6,), (0.5,), (0.65,), None, 0.0, {"adopt_unknown_set": False},
     False, "trained", "does not beat the unknown-scene set x-adapter"),
    ("a winning unknown-scene set is kept as a copy", (0.55,), (0.5,), (0.65,), None, 0.0, {}, True, "x-adapter", None),
    ("no copy on pseudo-labels", (0.55,), (0.5,), (0.65,), None, 0.0, {"labels": "pseudo"}, False, "trained",
     "does not beat the unknown-scene set"),
    ("no copy when the unknown-scene set ties the fallback", (0.45,), (0.5,), (0.5, 0.05), None, 0.0, {}, False,
     "trained", "no copy of x-adapter"),
    ("a refinement must beat the current version", (0.6,), (0.5,), None, (0.62,), 0.0, {}, False, "trained",
     "does not beat the current fog"),
    ("the classifier may not drop over the bound", (0.6,), (0.5,), None, None, 0.05, {}, False, "trained",
     "classifier top-1 drops 0.050"),
    ("point values without a level", (0.51,), (0.5,), None, None, 0.0, {"level": None}, True, "trained", None),
    ("a margin the win must clear", (0.51,), (0.5,), None, None, 0.0, {"level": None, "margin": 0.02}, False,
     "trained", "does not beat the fallback"),
]


@pytest.mark.parametrize("row", TABLE, ids=[r[0] for r in TABLE])
def test_gate_rules(row):
    _, new, fb, unk, cur, drop, rules, accepted, adopted, says = row
    d = case(new, fb, unk, cur, drop, **rules)
    assert d.accepted is accepted, d.reasons
    assert d.adopted == adopted
    if says is None:
        assert d.reasons == []
    else:
        assert any(says in r for r in d.reasons), d.reasons
    assert d.map50_adopted == (unk[0] if adopted != "trained" else new[0])
    assert set(d.to_dict()) >= {"map50_new", "ci_new", "adopted", "accepted", "reasons"}
