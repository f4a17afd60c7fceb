"""Paired on-road comparison of two drives over the same stream (outputs of drive.py).

Usage: python compare.py HIDDEN AGENT_A AGENT_B   (prints B - A on the hidden segment's frames,
on its frames the monitor called unknown in drive A, and on the known segments' frames)"""
import json
import sys

from adapt.study.drive_eval import drive_scorer
from detector.coco import paired_interval
from memory.store import Store

hidden, a_dir, b_dir = sys.argv[1], sys.argv[2], sys.argv[3]
scored = []
for d in (a_dir, b_dir):
    with Store.open(d, create=False, readonly=True) as st:
        frames, names = st.frames(), st.meta_get("class_names")
    scored.append(drive_scorer(frames, names))
(sa, ra), (sb, rb) = scored
assert [f.frame_index for f in ra] == [f.frame_index for f in rb], "not the same stream"
groups = {"hidden segment": [k for k, f in enumerate(ra) if f.true_scene == hidden],
          "hidden, unknown in A": [k for k, f in enumerate(ra) if f.true_scene == hidden and f.flagged],
          "known segments": [k for k, f in enumerate(ra) if f.true_scene != hidden]}
out = {}
for name, pos in groups.items():
    va, vb = sa.bootstrap_values(pos, 200, 0), sb.bootstrap_values(pos, 200, 0)
    ma, mb = sa.stats(pos)["map50"], sb.stats(pos)["map50"]
    ci = paired_interval(vb, va)
    out[name] = {"frames": len(pos), "a": round(ma, 4), "b": round(mb, 4), "b_minus_a": round(mb - ma, 4),
                 "ci95": None if ci is None else [round(c, 4) for c in ci]}
print(json.dumps({"hidden": hidden, "a": a_dir, "b": b_dir, "groups": out}))
