"""`rgbx dataset check`: JSON on stdout, readable table, exit 2 with one line for bad input."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from adapt.cli import app, main
from test_readers import make_folder, real, snapshot

REPO = Path(__file__).resolve().parents[1]


def test_msrs_json_through_the_real_entry_point():
    root = real("msrs")
    out = subprocess.run([sys.executable, "-m", "adapt", "dataset", "check", str(root), "--json"],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)  # ONE object, nothing else on stdout
    assert (s["pairs"], s["boxes"], s["labelled"]) == (50, 252, 50)
    assert s["classes"] == {"person": 193, "bicycle": 10, "car": 49}
    assert s["scenes"] == {"day": 10, "night": 40} and s["skipped"]["count"] == 0


def test_llvip_json_with_explicit_format(capsys):
    main(["dataset", "check", str(real("llvip")), "--json", "--format", "voc"])  # 0: returns
    s = json.loads(capsys.readouterr().out)
    assert (s["pairs"], s["labelled"], s["boxes"], s["classes"]) == (47, 9, 45, {"person": 45})


def test_table_output_and_alternative_labels(tmp_path):
    result = CliRunner().invoke(app, ["dataset", "check", str(real("msrs")),
                                      "--labels", "labels_thermal"])
    assert result.exit_code == 0, result.output
    assert "50 pairs" in result.output and "254" in result.output  # thermal person boxes


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    root = make_folder(tmp_path / "ds")
    (root / "labels" / "f01.txt").write_text("0 1.4 0.5 0.3 0.3\n")
    before = snapshot(root)
    with pytest.raises(SystemExit) as e:
        main(["dataset", "check", str(root), "--json"])
    assert e.value.code == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rgbx: error: ") and "f01.txt" in lines[0]
    assert captured.out == ""
    main(["dataset", "check", str(root), "--json", "--skip-bad"])
    s = json.loads(capsys.readouterr().out)
    assert s["pairs"] == 3 and s["skipped"]["count"] == 1
    assert snapshot(root) == before


def test_unknown_format_name_is_a_usage_error(tmp_path):
    result = CliRunner().invoke(app, ["dataset", "check", str(tmp_path), "--format", "kitti"])
    assert result.exit_code == 2
