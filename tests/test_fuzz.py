"""A small seeded fuzz of the two file inputs users hand-edit: a paired-COCO annotations file
(`dataset check`) and a drive spec (`render --drive`). Each case deletes a key or swaps a value
for another type, NaN/inf, a huge number or a path-like string, then runs the command in process.
Whatever the mutation, the command either succeeds or ends with exit 2 and one `rgbx: error:`
line under 500 characters, and a refused case changes no file."""
from __future__ import annotations

import copy
import json
import random
from pathlib import Path

import pytest

from adapt.cli import main
from test_bad_input import coco_dir, listing  # tests/ is on sys.path (rootdir conftest, prepend import mode)

CASES = 60
POOL = [None, True, -1, 0, 1, 2**70, -(2**70), 1e308, float("nan"), float("inf"), "", "x" * 600,
        "../../../etc/passwd", "/etc/hostname", [], {}, [1, 2], {"a": 1}, 3.5]


def paths(tree, prefix=()):
    """Every (container path, key) in a JSON tree."""
    out = []
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.append(prefix + (k,))
            out += paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out.append(prefix + (i,))
            out += paths(v, prefix + (i,))
    return out


def mutate(tree, rng: random.Random):
    t = copy.deepcopy(tree)
    where = rng.choice(paths(t))
    parent = t
    for k in where[:-1]:
        parent = parent[k]
    key = where[-1]
    if isinstance(parent, dict) and rng.random() < 0.3:
        del parent[key]
        return t, f"del {where}"
    value = rng.choice(POOL)
    parent[key] = value
    return t, f"{where} = {str(value)[:20]!r}"


def run(argv, root: Path, capsys) -> tuple[int, list[str]]:
    before = listing(root)
    try:
        main(argv)
        code = 0
    except SystemExit as e:
        code = e.code
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    if code != 0:
        assert listing(root) == before, "a refused case changed files"
    return code, err


def check(code: int, err: list[str], what: str) -> None:
    assert code in (0, 2), (what, code, err[-3:])
    if code == 2:
        errors = [line for line in err if line.startswith("rgbx: error:")]
        assert len(errors) == 1 and len(errors[0]) < 500, (what, err[-3:])


def test_fuzzed_coco_annotations(tmp_path, capsys):
    rng = random.Random(0)
    d = coco_dir(tmp_path)
    valid = json.loads((d / "annotations.json").read_text())
    for k in range(CASES):
        tree, what = mutate(valid, rng)
        (d / "annotations.json").write_text(json.dumps(tree))
        code, err = run(["dataset", "check", str(d), "--json"], tmp_path, capsys)
        check(code, err, what)


@pytest.mark.parametrize("seed", [0])
def test_fuzzed_drive_specs(seed, tmp_path, capsys):
    rng = random.Random(seed)
    valid = {"name": "s", "size": 64, "seed": 1, "fps": 2.5,
             "segments": [{"scene": "day", "frames": 2}, {"scene": "fog", "frames": 1}]}
    spec = tmp_path / "spec.json"
    for k in range(CASES):
        tree, what = mutate(valid, rng)
        spec.write_text(json.dumps(tree))
        out = tmp_path / f"o{k}"
        code, err = run(["render", "--drive", str(spec), "--out", str(out)], tmp_path, capsys)
        check(code, err, what)
