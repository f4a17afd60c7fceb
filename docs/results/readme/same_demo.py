"""`rgbx demo --plan tiny --json` through several trees of the repository, one after the other, and
the differences between consecutive ones (issue 19: the layout change must not change what the
demo prints). Keys that are paths, times or the environment are left out of the comparison
(`work`, `models`, `env`, `seconds`, `fps`). Trees come from `git archive COMMIT | tar -x -C DIR`:

    python docs/results/readme/same_demo.py OUT TREE [TREE ...]

Each tree's JSON is written to OUT/TREE-NAME.json; one line per consecutive pair is printed.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

IGNORED = {"work", "models", "env", "seconds", "fps"}


def _strip(o):
    if isinstance(o, dict):
        return {k: _strip(v) for k, v in o.items() if k not in IGNORED}
    if isinstance(o, list):
        return [_strip(v) for v in o]
    return o


def _diff(a, b, path: str = "") -> list[str]:
    if type(a) is not type(b):
        return [f"{path}: {a!r} vs {b!r}"]
    if isinstance(a, dict):
        out = [f"{path}/{k}: only in one" for k in sorted(set(a) ^ set(b))]
        for k in sorted(set(a) & set(b)):
            out += _diff(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} vs {len(b)} items"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _diff(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit(__doc__.strip().splitlines()[-3].strip())
    out, trees = Path(sys.argv[1]), [Path(t).resolve() for t in sys.argv[2:]]
    out.mkdir(parents=True, exist_ok=True)
    got = []
    for tree in trees:
        work = out / f"work-{tree.name}"
        env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
        res = subprocess.run([sys.executable, "-m", "adapt", "demo", "--plan", "tiny", "--work", str(work), "--json"],
                             env=env, cwd=out, capture_output=True, text=True)
        if res.returncode != 0:
            sys.exit(f"{tree}: rgbx demo exited {res.returncode}: {res.stderr.strip().splitlines()[-1:]}")
        (out / f"{tree.name}.json").write_text(res.stdout)
        got.append((tree.name, _strip(json.loads(res.stdout))))
    for (na, a), (nb, b) in zip(got, got[1:]):
        d = _diff(a, b)
        print(f"{na} -> {nb}: {len(d)} differences" + "".join(f"\n  {x}" for x in d[:20]))


if __name__ == "__main__":
    main()
