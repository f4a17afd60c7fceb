"""The model zoo: a stack packaged in fp16 with its manifest verifies, loads to fp32 and scores
what its manifest says; an edited file, another world or another recipe is refused in one line;
every shipped stack reproduces its manifest's test mAP@0.5 on a freshly rendered world."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

import adapt.zoo as zoo
from adapt.cli import main
from conftest import CLASSES, KNOWN
from detector.errors import ModelError

NAME = "tiny-deploy-fog"  # a name of the tiny plan; the stack itself is an untrained tiny model
TOLERANCE = 0.005  # the bound: a moved figure means the renderer, model code or a dependency changed


@pytest.fixture(scope="module")
def source(agent_world, tmp_path_factory) -> Path:
    """An untrained tiny stack at the preset's own image size, with a fitted monitor."""
    from adapt.novelty.base_fit import fit_base_monitor
    from adapt.novelty.monitor import MonitorConfig
    from detector.checkpoint import save_models
    from detector.model import RGBXDetector
    from scenarios.paired import PairedDataset

    torch.manual_seed(0)
    model = RGBXDetector.from_preset("tiny", list(CLASSES), scenes=list(KNOWN))
    for name in ("agnostic", "x-adapter", *KNOWN):
        model.add_set(name)
    d = save_models(model, tmp_path_factory.mktemp("zoo_src") / "models")
    (d / "stages").mkdir()
    (d / "stages" / "settings.json").write_text("{}")  # a training cache: must stay out of the stack
    fit_base_monitor(model, d, PairedDataset(agent_world.known), MonitorConfig(score="mahalanobis", tpr=0.99))
    return d


@pytest.fixture
def stacks(tmp_path, monkeypatch) -> Path:
    root = tmp_path / "stacks"
    monkeypatch.setattr(zoo, "STACKS", root)
    return root


@pytest.fixture(scope="module")
def packaged_once(source, agent_world, tmp_path_factory) -> Path:
    """Packaged once per module (its evaluation takes half a minute); tests get a copy."""
    from scenarios.paired import PairedDataset

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(zoo, "STACKS", tmp_path_factory.mktemp("zoo_once") / "stacks")
        return zoo.package(source, NAME, PairedDataset(agent_world.stills), seconds=12.5)


@pytest.fixture
def packaged(packaged_once, stacks) -> Path:
    return Path(shutil.copytree(packaged_once, stacks / packaged_once.name))


def test_a_packaged_stack_is_fp16_verifies_and_loads_to_fp32(packaged, source, agent_world):
    from detector.checkpoint import load_models
    from scenarios.paired import PairedDataset

    assert zoo.shipped() == [NAME] and zoo.problems(NAME) == []
    m = zoo.manifest(NAME)
    assert m["command"] == f"rgbx zoo train {NAME}" and m["train"]["seconds"] == 12.5 and m["hidden"] == "fog"
    assert m["world"] == zoo.world_fingerprint(zoo.parse_name(NAME)[0]) and m["train"]["machine"]["cpu"]
    assert "stages/settings.json" not in m["files"] and "monitor.json" in m["files"]
    assert set(m["map50"]) == {"test"} and set(m["map50"]["test"]["adaptive"]) >= {"all", "day", "night"}
    with safe_open(str(packaged / "x.safetensors"), framework="pt") as f:
        floats = [f.get_tensor(k).dtype for k in f.keys() if f.get_tensor(k).is_floating_point()]
    assert floats and set(floats) == {torch.float16}
    work = zoo.materialize(NAME, packaged.parent.parent / "work" / NAME)
    model, orig = load_models(work, "cpu"), load_models(source, "cpu")
    p, q = dict(model.x.named_parameters()), dict(orig.x.named_parameters())
    assert all(v.dtype == torch.float32 for v in p.values())
    assert max((p[k] - q[k]).abs().max().item() for k in p) < 1e-2  # fp16 rounding only
    again = zoo.evaluate_stack(work, zoo.parse_name(NAME)[0], PairedDataset(agent_world.stills), splits=("test",))
    assert again["test"] == m["map50"]["test"]  # the manifest's figures are the shipped weights'
    assert zoo.materialize(NAME, work) == work  # the same stack: reused


def test_an_edited_stale_or_unlisted_stack_is_refused(packaged, monkeypatch):
    raw = bytearray((packaged / "head.safetensors").read_bytes())
    raw[-1] ^= 1
    (packaged / "head.safetensors").write_bytes(bytes(raw))
    assert zoo.problems(NAME) == ["file head.safetensors does not match its sha256 in the manifest (edited or corrupt)"]
    with pytest.raises(ModelError, match=r"refused: file head.safetensors .*rgbx zoo train tiny-deploy-fog"):
        zoo.check(NAME)
    raw[-1] ^= 1
    (packaged / "head.safetensors").write_bytes(bytes(raw))
    (packaged / "notes.txt").write_text("x")
    assert zoo.problems(NAME) == ["file notes.txt is not in the manifest"]
    (packaged / "notes.txt").unlink()
    version = zoo.RENDER_VERSION
    monkeypatch.setattr(zoo, "RENDER_VERSION", version + 1)
    assert zoo.problems(NAME) == ["its world fingerprint differs from today's tiny world (render_version)"]
    monkeypatch.setattr(zoo, "RENDER_VERSION", version)
    m = json.loads((packaged / "manifest.json").read_text())
    m["recipe"]["score"] = "msp"
    (packaged / "manifest.json").write_text(json.dumps(m))
    assert zoo.problems(NAME) == ["the tiny plan's training recipe changed since it was trained"]


def test_cli_lists_shows_and_verifies(packaged, capsys):
    main(["zoo", "list", "--json"])
    assert [s["name"] for s in json.loads(capsys.readouterr().out)["stacks"]] == [NAME]
    main(["zoo", "show", NAME, "--json"])
    assert json.loads(capsys.readouterr().out)["files"] == zoo.manifest(NAME)["files"]
    main(["zoo", "verify", "--json"])
    assert json.loads(capsys.readouterr().out)["stacks"][NAME] == {"ok": True, "problems": []}
    shutil.copyfile(packaged / "rgb.safetensors", packaged / "x.safetensors")
    with pytest.raises(SystemExit) as e:
        main(["zoo", "verify"])
    assert e.value.code == 2
    cap = capsys.readouterr()
    assert cap.out.strip() == f"{NAME}: refused: file x.safetensors does not match its sha256 in the manifest (edited or corrupt)"
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rgbx: error: 1 stale or edited zoo stack(s): tiny-deploy-fog"), err
    for args, what in ((["show", "nosuch"], "nosuch"), (["show", "tiny-deploy-rain"], "rain"),
                       (["verify", "demo-oracle-x"], "demo-oracle-x")):
        with pytest.raises(SystemExit) as e:
            main(["zoo", *args])
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and what in err[0] and err[0].startswith("rgbx: error:"), err


# ---- the shipped stacks -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def fresh_worlds(tmp_path_factory):
    """Each plan's world, rendered anew here (not read from any work folder)."""
    from adapt.study.stages import plan_world

    cache: dict = {}

    def world(plan):
        if plan.name not in cache:
            cache[plan.name] = plan_world(plan, tmp_path_factory.mktemp(f"world-{plan.name}") / "world")
        return cache[plan.name]

    return world


@pytest.mark.slow
@pytest.mark.parametrize("name", zoo.shipped())
def test_a_shipped_stack_reproduces_its_manifest(name, fresh_worlds, tmp_path):
    """The regression test: the shipped weights on a freshly rendered seeded test split give the
    manifest's mAP@0.5 per mode to within 0.005; a renderer, model or dependency change that moves
    them fails here instead of passing unseen."""
    m = zoo.check(name)
    plan, _ = zoo.parse_name(name)
    work = zoo.materialize(name, tmp_path / name)
    got = zoo.evaluate_stack(work, plan, fresh_worlds(plan), splits=("test",))["test"]
    for mode, per in m["map50"]["test"].items():
        assert abs(got[mode]["all"] - per["all"]) <= TOLERANCE, (mode, got[mode]["all"], per["all"])


def test_the_zoo_ships_the_demo_stack():
    assert "demo-deploy-night" in zoo.shipped(), "rgbx demo would train for half an hour: ship its stack"


def test_a_study_takes_a_matching_stack_into_a_fresh_folder_only(packaged, tmp_path):
    from adapt.study.loso import from_zoo

    plan, hidden = zoo.parse_name(NAME)
    lines: list[str] = []
    from_zoo(plan, hidden, tmp_path / "fresh", True, lines.append)
    assert zoo.source_of(tmp_path / "fresh") == NAME and lines == [f"  fog baseline: the shipped zoo stack {NAME}"]
    (tmp_path / "mine").mkdir()
    from_zoo(plan, hidden, tmp_path / "mine", True, lines.append)  # a folder of the user's: left alone
    from_zoo(plan, hidden, tmp_path / "off", False, lines.append)  # --retrain
    assert zoo.source_of(tmp_path / "mine") == "trained" and not (tmp_path / "off").exists()
    from_zoo(plan.with_(per_scene=plan.per_scene + 1), hidden, tmp_path / "other", True, lines.append)
    assert not (tmp_path / "other").exists() and "another world or recipe" in lines[-1]


def test_every_shipped_file_is_package_data():
    """A non-editable install gets the zoo: every file under adapt/stacks matches a package-data
    glob of pyproject.toml (what `pip wheel .` then packs; checked once against a built wheel)."""
    import fnmatch

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    root = Path(zoo.__file__).resolve().parents[1]
    globs = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["adapt"]
    stacks = root / "adapt" / "stacks"
    files = [p.relative_to(root / "adapt").as_posix() for p in stacks.rglob("*") if p.is_file()]
    assert files
    missed = [f for f in files if not any(fnmatch.fnmatchcase(f, g) and f.count("/") == g.count("/") for g in globs)]
    assert not missed, f"not package data (add a glob to pyproject.toml): {missed}"
