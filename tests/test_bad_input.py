"""Bad input, table-driven: every case ends with exit 2, exactly one `rgbx: error:` line under
500 characters on stderr, and no file changed under the test's folder (a hash listing before and
after). The cases are the "accepted but wrong" and "unbounded" classes of the bad-input issue."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from adapt import zoo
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


def coco_dir(root: Path, **over) -> Path:
    """A one-image paired-COCO folder whose annotations.json has the keys of ``over`` replaced."""
    import cv2
    import numpy as np

    d = root / "data"
    for sub in ("rgb", "x"):
        (d / sub).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / sub / "a.png"), np.zeros((32, 32, 3) if sub == "rgb" else (32, 32), np.uint8))
    coco = {"images": [{"id": 1, "file_name": "a.png", "width": 32, "height": 32}],
            "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5]}],
            "categories": [{"id": 1, "name": "person"}], **over}
    (d / "annotations.json").write_text(json.dumps(coco))
    return d


def store_dir(root: Path) -> Path:
    from memory.store import Store

    Store.open(root / "agent", create=True).close()
    return root / "agent"


def old_store(root: Path) -> Path:
    """A store at schema version 1 (a rejected command must not migrate it)."""
    import sqlite3

    from sqlite_utils import Database

    from memory.schema import migrate

    (root / "old").mkdir()
    db = Database(sqlite3.connect(root / "old" / "store.db", isolation_level=None))
    migrate(db, target=1)
    db.execute("INSERT INTO frames(drive, frame_index, flagged, created) VALUES ('d', 7, 0, 0)")
    db.conn.close()
    return root / "old"


def labels_file(root: Path) -> Path:
    (root / "labels.json").write_text(json.dumps({"images": [], "annotations": [], "categories": []}))
    return root / "labels.json"


def stack_with(root: Path, **x_over) -> Path:
    """A copy of the shipped demo stack's model.json (weights are not read before it) with the X
    branch's config keys replaced."""
    m = root / "m"
    m.mkdir()
    d = json.loads((Path(zoo.__file__).parent / "stacks" / "demo-deploy-night" / "model.json").read_text())
    d["config"]["x"].update(x_over)
    (m / "model.json").write_text(json.dumps(d))
    return m


def non_utf8_spec(root: Path) -> Path:
    p = root / "spec.json"
    p.write_bytes(b"\xff\xfe{}")
    return p


def a_file(root: Path) -> Path:
    (root / "f").write_text("x")
    return root / "f"


def unsplit_world(root: Path) -> Path:
    from scenarios.world import render_dataset

    return render_dataset(root / "w", ["day", "fog"], 2, 64, "thermal", 0, None)


CASES = {
    "train base on a folder without splits": lambda r: ["train", "base", "--data", str(unsplit_world(r)),
                                                         "--out", str(r / "m")],
    # tracebacks before: one check per input kind now
    "category without a name": lambda r: ["dataset", "check", str(coco_dir(r, categories=[{"id": 1}]))],
    "images entry not an object": lambda r: ["dataset", "check", str(coco_dir(r, images=[5]))],
    "duplicated image id": lambda r: ["dataset", "check", str(coco_dir(r, images=[
        {"id": 1, "file_name": "a.png", "width": 32, "height": 32}] * 2))],
    "infinite image width": lambda r: ["dataset", "check", str(coco_dir(r, images=[
        {"id": 1, "file_name": "a.png", "width": 1e999, "height": 32}]))],
    "drive spec not UTF-8": lambda r: ["render", "--drive", str(non_utf8_spec(r)), "--out", str(r / "o")],
    "negative render seed": lambda r: ["render", "--seed", "-1", "--per-scene", "1", "--out", str(r / "o")],
    "out under a file": lambda r: ["render", "--per-scene", "1", "--out", str(a_file(r) / "o")],
    "keep-last beyond SQLite": lambda r: ["memory", "prune", str(store_dir(r)), "--keep-last", str(10**30)],
    "import-labels given a folder": lambda r: ["memory", "import-labels", str(store_dir(r)), "1", str(r)],
    "negative image_size": lambda r: ["eval", "--models", str(stack_with(r, image_size=-5)), "--data", str(r / "d")],
    "absurd image_size": lambda r: ["eval", "--models", str(stack_with(r, image_size=10**9)), "--data", str(r / "d")],
    "image_size as text": lambda r: ["eval", "--models", str(stack_with(r, image_size="128")), "--data", str(r / "d")],
    "exposure on the paper protocol": lambda r: ["loso", "--plan", "demo", "--hide", "night", "--protocol", "paper",
                                                 "--exposure", "150", "--out", str(r / "o")],
    "exposure of an unknown variant": lambda r: ["loso", "--plan", "demo", "--hide", "night", "--protocol", "deploy",
                                                 "--exposure", "150", "--variants", "x-bn,magic", "--out", str(r / "o")],
    "exposure of no frames": lambda r: ["loso", "--plan", "demo", "--hide", "night", "--protocol", "deploy",
                                        "--exposure", "150,0", "--out", str(r / "o")],
    # a rejected command changes nothing, not even an old store's schema or folders
    "retire no set on an old store": lambda r: ["bank", "retire", str(old_store(r)), "nosuch"],
    "rename no set on an old store": lambda r: ["bank", "rename", str(old_store(r)), "nosuch", "x"],
    "retry no job on an old store": lambda r: ["jobs", "retry", str(old_store(r)), "999"],
    "labels for no candidate on an old store": lambda r: ["memory", "import-labels", str(old_store(r)), "5",
                                                          str(labels_file(r))],
    "prune keep-last 0 on an old store": lambda r: ["memory", "prune", str(old_store(r)), "--keep-last", "0"],
    # accepted but wrong, and unbounded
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
        "max-frames -1": "--max-frames", "eval min-confidence below 0": "--min-confidence",
        "category without a name": "non-empty name", "images entry not an object": "list of objects",
        "duplicated image id": "used twice", "infinite image width": "whole number",
        "drive spec not UTF-8": "UTF-8", "negative render seed": "--seed", "out under a file": "is a file",
        "keep-last beyond SQLite": "1..2**62", "import-labels given a folder": "not a file",
        "negative image_size": "image_size must be", "absurd image_size": "32..4096",
        "image_size as text": "image_size must be int", "train base on a folder without splits": "need train and val",
        "exposure on the paper protocol": "--protocol deploy", "exposure of an unknown variant": "'magic'",
        "exposure of no frames": "1..100000", "retire no set on an old store": "nosuch",
        "rename no set on an old store": "no set 'nosuch'", "retry no job on an old store": "999",
        "labels for no candidate on an old store": "candidate", "prune keep-last 0 on an old store": "keep-last"}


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


@pytest.mark.parametrize("sig, code, line", [(signal.SIGTERM, 143, "rgbx: terminated"),
                                             (signal.SIGINT, 130, "rgbx: interrupted")])
def test_a_render_stopped_by_a_signal_says_so_and_leaves_no_temp_folder(sig, code, line, tmp_path):
    spec = spec_file(tmp_path, segments=[{"scene": "day", "frames": 5000}])
    before = listing(tmp_path)
    # the child's SIGINT at its default even where this test runs with it ignored (a background job)
    p = subprocess.Popen([sys.executable, "-m", "adapt", "render", "--drive", str(spec), "--out", str(tmp_path / "o")],
                         stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.default_int_handler))
    try:
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob(".o.tmp-*")) and time.monotonic() < deadline:  # rendering has begun
            time.sleep(0.1)
        assert list(tmp_path.glob(".o.tmp-*")), "the render never started"
        time.sleep(1.0)
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == code, err
    assert err.strip().splitlines()[-1] == line, err
    assert listing(tmp_path) == before


def test_rendered_folders_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        main(["render", "--per-scene", "1", "--scenes", "day", "--size", "64", "--out", str(tmp_path / "o")])
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "o").stat().st_mode) == 0o755


def test_skip_bad_drops_a_coco_entry_that_fails_at_indexing(tmp_path, capsys):
    d = coco_dir(tmp_path, images=[{"id": 1, "file_name": "a.png", "width": 32, "height": 32},
                                   {"id": 2, "file_name": "gone.png", "width": 32, "height": 32}])
    with pytest.raises(SystemExit):
        main(["dataset", "check", str(d), "--json"])  # without it: the first bad entry is the error
    assert "missing partner" in capsys.readouterr().err
    main(["dataset", "check", str(d), "--json", "--skip-bad"])
    out = json.loads(capsys.readouterr().out)
    assert out["pairs"] == 1 and out["skipped"]["count"] == 1, out


def test_dataset_check_counts_scenes_csv_rows_that_name_no_pair(tmp_path, capsys):
    from test_readers import make_folder  # tests/ is on sys.path (rootdir conftest, prepend import mode)

    root = make_folder(tmp_path / "ds")
    with open(root / "scenes.csv", "a") as f:
        f.write("gone,fog\n")
    main(["dataset", "check", str(root), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["scenes_csv_unmatched"] == {"count": 1, "names": ["gone"]}, out
