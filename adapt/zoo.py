"""The model zoo: trained base stacks shipped inside rgbx (`rgbx zoo`), so a demo or a study
starts from trained detectors instead of half an hour of training.

A stack is a models directory as `rgbx train base` and the monitor fit leave it, less the
training caches, with its network weights in fp16 (loaded back to fp32), under
``adapt/stacks/NAME/`` beside ``manifest.json``: the command that trained it, the commit, the
fingerprint of the world that made its data, every file's sha256, training seconds and machine,
and validation and test mAP@0.5 per mode and scene. A stack whose files, world, plan recipe or
model code no longer match is refused with one line that names the command to retrain it: it is
never used silently.

Names: ``PLAN-oracle`` (every scene) and ``PLAN-deploy-SCENE`` (the scene hidden from
everything: detectors, sets, classifier), e.g. ``demo-deploy-night``, the stack `rgbx demo` uses.
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from adapt.envinfo import environment
from detector.checkpoint import file_sha256
from detector.config import get_preset, to_dict
from detector.errors import ModelError
from detector.files import atomic_folder
from detector.model import preset_config
from scenarios.loso import LosoPlan, get_plan
from scenarios.world import RENDER_VERSION

STACKS = Path(__file__).with_name("stacks")
MANIFEST = "manifest.json"
KIND, FORMAT = "rgbx_zoo_stack", 1
MARKER = "zoo.json"  # written into a work copy: which stack and manifest it came from
# network weights stored in fp16; the monitor's arrays keep their precision (a covariance inverse)
HALF = ("rgb.safetensors", "x.safetensors", "head.safetensors", "classifier.safetensors")
SKIP = ("stages", "train_seconds.json", MARKER)  # training caches and work-copy notes stay out
EVAL_SPLITS = ("val", "test")
Log = Callable[[str], None]


# ---- names and fingerprints -------------------------------------------------------------------
def stack_name(plan: str, hidden: str | None) -> str:
    return f"{plan}-oracle" if hidden is None else f"{plan}-deploy-{hidden}"


def parse_name(name: str) -> tuple[LosoPlan, str | None]:
    """``name`` -> (plan, hidden scene or None for the oracle); a name of no plan is an error."""
    plan_name, _, rest = name.partition("-")
    try:
        plan = get_plan(plan_name)
    except Exception:
        raise ModelError(f"zoo stack name {name[:80]!r}: expected PLAN-oracle or PLAN-deploy-SCENE") from None
    if rest == "oracle":
        return plan, None
    if rest.startswith("deploy-") and rest[len("deploy-"):] in plan.scenes:
        return plan, rest[len("deploy-"):]
    raise ModelError(f"zoo stack name {name[:80]!r}: expected {plan.name}-oracle or {plan.name}-deploy-SCENE "
                     f"(SCENE one of {', '.join(plan.scenes)})")


def world_fingerprint(plan: LosoPlan) -> dict:
    """What decides the stills a stack was trained and scored on."""
    return {"scenes": list(plan.scenes), "per_scene": plan.per_scene, "size": plan.size, "modality": plan.modality,
            "seed": plan.seed, "splits": dict(plan.splits), "render_version": RENDER_VERSION}


def recipe(plan: LosoPlan, hidden: str | None) -> dict:
    """The training settings of a stack (what `ensure_base` is called with)."""
    return {"preset": plan.preset, "exclude": hidden, "score": plan.novelty_score,
            "hysteresis": dict(plan.hysteresis), "max_epochs": plan.max_epochs}


def train_command(name: str) -> str:
    return f"rgbx zoo train {name}"


# ---- reading and checking ---------------------------------------------------------------------
def shipped() -> list[str]:
    """Names of the stacks in this installation."""
    if not STACKS.is_dir():
        return []
    return sorted(p.name for p in STACKS.iterdir() if not p.name.startswith(".") and (p / MANIFEST).is_file())


def stack_dir(name: str) -> Path:
    parse_name(name)
    d = STACKS / name
    if not (d / MANIFEST).is_file():
        have = ", ".join(shipped()) or "none"
        raise ModelError(f"zoo stack {name!r} is not shipped (shipped: {have}); train it with `{train_command(name)}`")
    return d


def manifest(name: str) -> dict:
    path = stack_dir(name) / MANIFEST
    try:
        m = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(m, dict) or m.get("kind") != KIND or not isinstance(m.get("format"), int) or m["format"] > FORMAT:
        raise ModelError(f"{path}: not a zoo manifest this rgbx reads (kind {KIND!r}, format <= {FORMAT})")
    return m


def _listed(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file() and p.name != MANIFEST)


def problems(name: str) -> list[str]:
    """Why stack ``name`` may not be used (empty: it may)."""
    plan, hidden = parse_name(name)
    d, m = stack_dir(name), manifest(name)
    found = []
    files = m.get("files", {})
    for rel, sha in files.items():
        p = d / rel
        if not p.is_file():
            found.append(f"file {rel} is missing")
        elif file_sha256(p) != sha:
            found.append(f"file {rel} does not match its sha256 in the manifest (edited or corrupt)")
    extra = [f for f in _listed(d) if f not in files]
    if extra:
        found.append(f"file {extra[0]} is not in the manifest")
    world = world_fingerprint(plan)
    if m.get("world") != world:
        diff = sorted(k for k in world if (m.get("world") or {}).get(k) != world[k])
        found.append(f"its world fingerprint differs from today's {plan.name} world ({', '.join(diff) or 'format'})")
    if m.get("recipe") != recipe(plan, hidden):
        found.append(f"the {plan.name} plan's training recipe changed since it was trained")
    try:
        cfg = json.loads((d / "model.json").read_text())["config"]
        p = get_preset(cfg["preset"])
        want = preset_config(p, cfg["class_names"], fusion=replace(p.fusion, block=cfg["fusion"]["block"],
                                                                      head=cfg["fusion"]["head"]))
        if to_dict(want) != cfg:
            found.append(f"the model code now builds another config for preset {cfg['preset']!r}")
    except (OSError, ValueError, KeyError, TypeError, ModelError) as e:
        found.append(f"model.json cannot be checked ({type(e).__name__}: {str(e)[:80]})")
    return found


def check(name: str) -> dict:
    """The manifest of a usable stack; a stale or edited one is a one-line ModelError."""
    found = problems(name)
    if found:
        raise ModelError(f"zoo stack {name!r} refused: {found[0]}; retrain it with `{train_command(name)}` "
                         f"(or run with --retrain)")
    return manifest(name)


def materialize(name: str, dest: Path) -> Path:
    """A checked work copy of stack ``name`` at ``dest`` (reused when it is the same stack)."""
    m = check(name)
    sha = file_sha256(stack_dir(name) / MANIFEST)
    marker = dest / MARKER
    if marker.is_file() and json.loads(marker.read_text()).get("manifest_sha256") == sha:
        return dest
    with atomic_folder(dest) as tmp:
        shutil.copytree(stack_dir(name), tmp, ignore=shutil.ignore_patterns(MANIFEST), dirs_exist_ok=True)
        (tmp / MARKER).write_text(json.dumps({"stack": name, "manifest_sha256": sha, "commit": m.get("commit")}))
    return dest


# ---- making a stack ---------------------------------------------------------------------------
def _halve(src: Path, dst: Path) -> None:
    """Copy a safetensors file with its floating tensors in fp16 (metadata kept)."""
    with safe_open(str(src), framework="pt") as f:
        meta = f.metadata()
        state = {k: f.get_tensor(k) for k in f.keys()}
    state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    save_file(state, str(dst), metadata=meta)


def _copy_halved(src: Path, dst: Path) -> None:
    for p in sorted(src.rglob("*")):
        rel = p.relative_to(src)
        if rel.parts[0] in SKIP or not p.is_file():
            continue
        out = dst / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        if rel.parts[0] == "sets" and p.suffix == ".safetensors" or str(rel) in HALF:
            _halve(p, out)
        else:
            shutil.copyfile(p, out)
    for js in (dst / "sets").glob("*.json"):  # each set file records its own sha256
        info = json.loads(js.read_text())
        info["sha256"] = file_sha256(js.with_suffix(".safetensors"))
        js.write_text(json.dumps(info, indent=2, sort_keys=True))


def evaluate_stack(models: Path, plan: LosoPlan, ds, splits=EVAL_SPLITS, progress=None) -> dict:
    """mAP@0.5 per mode and scene (with ``all``) on each split, as the manifest records it."""
    from adapt.study.stages import agent_config
    from adapt.study.loso import BASE_MODES
    from detector.checkpoint import load_models
    from detector.evaluate import evaluate
    from detector.model import LATE

    model = load_models(models, "cpu")
    conf = agent_config(plan, "gt").min_confidence
    out = {}
    for split in splits:
        if not ds.indices(split=split):  # a dataset without this split (small test worlds)
            continue
        ev = evaluate(model, ds, (*BASE_MODES, LATE), indices=ds.indices(split=split), min_confidence=conf, seed=plan.seed,
                      progress=progress)
        out[split] = {mode: {s: round(v, 4) for s, v in per.items()} for mode, per in ev["map50"].items()}
    return out


def package(models: Path, name: str, ds, seconds: float | None, into: Path | None = None, log: Log | None = None,
            progress=None) -> Path:
    """Write stack ``name`` from a trained models directory: fp16 copy, evaluation, manifest."""
    log = log or (lambda line: None)
    plan, hidden = parse_name(name)
    models, into = Path(models), Path(into or STACKS)
    if not (models / "model.json").is_file() or not (models / "monitor.json").is_file():
        raise ModelError(f"{models}: not a trained base stack with its monitor (model.json, monitor.json)")
    with atomic_folder(into / name) as tmp:
        _package_into(tmp, models, name, plan, hidden, ds, seconds, log, progress)
    return into / name


def _package_into(tmp: Path, models: Path, name: str, plan, hidden, ds, seconds, log: Log, progress) -> None:
    _copy_halved(models, tmp)
    log(f"{name}: evaluating the fp16 stack on {', '.join(EVAL_SPLITS)}")
    scores = evaluate_stack(tmp, plan, ds, progress=progress)
    log(f"{name}: evaluating the fp32 original on test (the cost of fp16)")
    fp32 = evaluate_stack(models, plan, ds, splits=("test",), progress=progress)["test"]
    env = environment()
    m = {"kind": KIND, "format": FORMAT, "name": name, "plan": plan.name, "hidden": hidden,
         "protocol": "deploy" if hidden else "all scenes", "recipe": recipe(plan, hidden),
         "command": train_command(name), "commit": env["commit"], "world": world_fingerprint(plan),
         "dtype": "float16 weights (loaded to float32)", "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
         "train": {"seconds": None if seconds is None else round(seconds, 1), "machine": env},
         "map50": scores, "fp32_test_map50_all": {mode: per["all"] for mode, per in fp32.items()},
         "files": {rel: file_sha256(tmp / rel) for rel in _listed(tmp)}}
    (tmp / MANIFEST).write_text(json.dumps(m, indent=1, sort_keys=True) + "\n")


def train(name: str, work: Path, device: str = "auto", log: Log | None = None, progress=None,
          into: Path | None = None) -> Path:
    """Train stack ``name`` from nothing in ``work`` (a rerun resumes it) and package it."""
    from adapt.study.stages import ensure_base, plan_world

    log = log or (lambda line: None)
    plan, hidden = parse_name(name)
    work = Path(work)
    ds = plan_world(plan, work / "world", progress)
    out = work / name
    timing = out / "train_seconds.json"
    t0 = time.perf_counter()
    ensure_base(ds, out, plan.preset, exclude=hidden, score=plan.novelty_score, hysteresis=plan.hysteresis,
                device=device, max_epochs=plan.max_epochs, progress=progress,
                stage=lambda part, what: log(f"  {part}: {what}"))
    if not timing.is_file():
        timing.write_text(json.dumps({"seconds": time.perf_counter() - t0, "threads": torch.get_num_threads()}))
    seconds = json.loads(timing.read_text())["seconds"]
    return package(out, name, ds, seconds, into=into, log=log, progress=progress)


def matching(plan: LosoPlan, hidden: str | None, log: Log | None = None) -> str | None:
    """The shipped stack trained with exactly ``plan``'s world and recipe for ``hidden`` (None:
    the oracle), checked; None when the zoo has none (a modified plan trains its own)."""
    name = stack_name(plan.name, hidden)
    if name not in shipped():
        return None
    m = manifest(name)
    if m.get("world") != world_fingerprint(plan) or m.get("recipe") != recipe(plan, hidden):
        if log is not None:
            log(f"  zoo stack {name} was trained on another world or recipe than this plan's: training instead")
        return None
    check(name)
    return name


def source_of(models: Path) -> str:
    """Where a models directory came from: its zoo stack's name, or 'trained'."""
    marker = Path(models) / MARKER
    return json.loads(marker.read_text())["stack"] if marker.is_file() else "trained"
