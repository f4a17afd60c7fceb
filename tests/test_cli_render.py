"""`rgbx render`: datasets, drives, stats, and bad input (one line, exit 2, nothing written)."""
from __future__ import annotations

import json

import pytest

from adapt.cli import main
from scenarios.paired import PairedDataset


def run(argv, capsys):
    code = 0
    try:
        main(argv)
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def test_render_dataset_with_contact_sheet(tmp_path, capsys):
    out = tmp_path / "ds"
    code, stdout, _ = run(["render", "--scenes", "day,night", "--per-scene", "3", "--size", "64",
                           "--seed", "2", "--out", str(out), "--splits", "0.67,0.33", "--json"],
                          capsys)
    assert code == 0
    res = json.loads(stdout)
    assert res["pairs"] == 6 and res["pairs_per_s"] > 0
    assert (out / "contact_sheet.png").stat().st_size > 0
    ds = PairedDataset(out)
    assert ds.scenes == ["day", "night"] and len(ds.indices(split="train")) == 4


def test_refuses_non_empty_out_unless_force(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "x.txt").write_text("keep")
    code, _, err = run(["render", "--scenes", "day", "--per-scene", "1", "--size", "48",
                        "--out", str(out)], capsys)
    assert code == 2 and "not empty" in err and len(err.strip().splitlines()) == 1
    assert [p.name for p in out.iterdir()] == ["x.txt"]
    code, _, _ = run(["render", "--scenes", "day", "--per-scene", "1", "--size", "48",
                      "--out", str(out), "--force"], capsys)
    assert code == 0 and len(PairedDataset(out)) == 1


@pytest.mark.parametrize("args, msg", [
    (["--scenes", "day,moon"], "unknown scene 'moon'"),
    (["--size", "7"], "size"),
    (["--per-scene", "0"], "per-scene"),
    (["--splits", "0.5,x"], "--splits"),
    (["--modality", "sonar"], "modality"),
    (["--density", "-1"], "density"),
    (["--classes", "person,tank"], "unknown class 'tank'"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, args, msg):
    out = tmp_path / "ds"
    code, _, err = run(["render", "--out", str(out), "--per-scene", "1"] + args, capsys)
    assert code == 2 and msg in err and err.startswith("rgbx: error:")
    assert list(tmp_path.iterdir()) == []


def test_render_drive(tmp_path, capsys):
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"name": "s", "size": 64, "segments": [
        {"scene": "day", "frames": 4}, {"scene": "night", "frames": 4}]}))
    code, stdout, _ = run(["render", "--drive", str(spec), "--out", str(tmp_path / "d")], capsys)
    assert code == 0 and "8 pairs" in stdout
    assert (tmp_path / "d" / "contact_sheet.png").exists()
    bad = tmp_path / "b.json"
    bad.write_text(json.dumps({"name": "b", "segments": [{"scene": "lava", "frames": 2}]}))
    code, _, err = run(["render", "--drive", str(bad), "--out", str(tmp_path / "e")], capsys)
    assert code == 2 and "lava" in err and not (tmp_path / "e").exists()


def test_stats_json(capsys):
    code, stdout, _ = run(["render", "--stats", "--scenes", "day,fog", "--per-scene", "4",
                           "--size", "64", "--json"], capsys)
    assert code == 0
    t = json.loads(stdout)["scenes"]
    assert set(t) == {"day", "fog"} and t["day"]["winner"] == "rgb" and t["fog"]["winner"] == "x"
