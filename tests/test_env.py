"""The environment: installed from the lock, and recorded beside every JSON report."""
from __future__ import annotations

import json
import os
import re
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement

from adapt.cli import main
from adapt.envinfo import environment, installed_packages

ROOT = Path(__file__).resolve().parents[1]
INSTALLERS = {"pip", "setuptools"}  # pip-compile leaves them out by default: the venv brings its own


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _lock() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", line)
        if m:
            pins[_norm(m.group(1))] = m.group(2)
    return pins


def _needed(extras=("test",)) -> set[str]:
    """Every distribution rgbx (with ``extras``) pulls in, transitive ones included."""
    seen, todo = set(), [(r, set(extras)) for r in metadata.requires("rgbx") or []]
    while todo:
        spec, ex = todo.pop()
        req = Requirement(spec)
        if req.marker is not None and not any(req.marker.evaluate({"extra": e}) for e in (ex or {""})):
            continue
        name = _norm(req.name)
        if name in seen:
            continue
        seen.add(name)
        todo += [(r, set(req.extras)) for r in metadata.requires(name) or []]
    return seen


def test_every_package_rgbx_needs_is_installed_at_its_locked_version():
    pins, have = _lock(), {_norm(k): v for k, v in installed_packages().items()}
    needed = _needed()
    assert {"torch", "effdet", "numpy", "sqlite-utils", "pytest"} <= needed  # the walk found the tree
    unlocked = sorted(needed - set(pins) - INSTALLERS)
    assert not unlocked, f"needed but not in requirements.lock (re-run pip-compile, README): {unlocked}"
    off = {n: (have.get(n), pins[n]) for n in needed - INSTALLERS if have.get(n, "").split("+")[0] != pins[n].split("+")[0]}
    assert not off, f"installed version differs from the lock (installed, locked): {off}"


def test_environment_names_the_host_and_the_thread_settings():
    import torch

    env = environment()
    assert env["cpu"] and env["cores"] >= 1 and env["python"].count(".") == 2
    assert env["packages"]["torch"].startswith(torch.__version__.split("+")[0])
    assert env["torch"]["threads"] == torch.get_num_threads()
    assert env["torch"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert env["vars"].get("OMP_NUM_THREADS") == os.environ["OMP_NUM_THREADS"]  # conftest sets it when unset
    assert "all_packages" not in env and len(environment(full=True)["all_packages"]) >= len(env["packages"])


def test_env_command_and_json_reports_carry_the_environment(tmp_path, capsys):
    main(["env", "--json"])
    env = json.loads(capsys.readouterr().out)
    assert env["packages"]["effdet"] == "0.4.1" and "env" not in env
    main(["render", "--scenes", "day", "--per-scene", "2", "--size", "64", "--out", str(tmp_path / "w"), "--json"])
    rendered = json.loads(capsys.readouterr().out)
    assert rendered["pairs"] == 2 and rendered["env"]["cpu"] == env["cpu"]
    main(["dataset", "check", str(tmp_path / "w"), "--json"])
    checked = json.loads(capsys.readouterr().out)
    assert checked["env"]["packages"] == env["packages"]
