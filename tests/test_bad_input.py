"""Bad input, table-driven: every case ends with exit 2, exactly one `rgbx: error:` line under
500 characters on stderr, and no file changed under the test's folder (a hash listing before and
after). The cases are the "accepted but wrong" and "unbounded" classes of the bad-input issue."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from adapt.cli import main
from detector.bank import check_set_name
from detector.errors import ModelError


def listing(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


def spec_file(root: Path, **over) -> Path:
    d = {"name": "s", "size": 64, "segments": [{"scene": "day", "frames": 2}], **over}
    p = root / "spec.json"
    p.write_text(json.dumps(d))
    return p


CASES = {
    "drive name with a trailing newline": lambda r: ["render", "--drive", str(spec_file(r, name="s\n")), "--out", str(r / "o")],
    "a billion frames": lambda r: ["render", "--drive", str(spec_file(r, segments=[{"scene": "day", "frames": 10**9}])),
                                   "--out", str(r / "o")],
    "frames in all over the bound": lambda r: ["render", "--drive", str(spec_file(
        r, segments=[{"scene": "day", "frames": 60_000}, {"scene": "fog", "frames": 60_000}])), "--out", str(r / "o")],
    "a huge value is cut short": lambda r: ["render", "--drive", str(spec_file(r, seed=["x" * 10_000] * 1000)),
                                            "--out", str(r / "o")],
    "duplicate classes": lambda r: ["render", "--classes", "person,car,person", "--per-scene", "1", "--out", str(r / "o")],
    "negative sheet": lambda r: ["render", "--sheet-per-scene", "-1", "--per-scene", "1", "--out", str(r / "o")],
    "min-confidence above 1": lambda r: ["drive", "--models", str(r / "m"), "--agent", str(r / "a"),
                                         "--drive", str(spec_file(r)), "--min-confidence", "2"],
    "trigger-frames 0": lambda r: ["drive", "--models", str(r / "m"), "--agent", str(r / "a"),
                                   "--drive", str(spec_file(r)), "--trigger-frames", "0"],
    "max-frames -1": lambda r: ["drive", "--models", str(r / "m"), "--agent", str(r / "a"),
                                "--drive", str(spec_file(r)), "--max-frames", "-1"],
    "eval min-confidence below 0": lambda r: ["eval", "--models", str(r / "m"), "--data", str(r / "d"),
                                              "--min-confidence", "-0.5"],
}


# what the line must name (the right check refused it, not a later one by luck)
SAYS = {"drive name with a trailing newline": "name must be", "a billion frames": "1..100000",
        "frames in all over the bound": "at most 100000", "a huge value is cut short": "seed",
        "duplicate classes": "listed twice", "negative sheet": "--sheet-per-scene",
        "min-confidence above 1": "--min-confidence", "trigger-frames 0": "--trigger-frames",
        "max-frames -1": "--max-frames", "eval min-confidence below 0": "--min-confidence"}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_one_line_exit_2_and_changes_nothing(case, tmp_path, capsys):
    argv = CASES[case](tmp_path)
    before = listing(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert e.value.code == 2, err
    assert len(lines) == 1 and lines[0].startswith("rgbx: error:"), err
    assert len(lines[0]) < 500, len(lines[0])
    assert SAYS[case] in lines[0], lines[0]
    assert listing(tmp_path) == before


def test_set_names_refuse_a_trailing_newline():
    assert check_set_name("new-1") == "new-1"
    with pytest.raises(ModelError):
        check_set_name("new-1\n")
