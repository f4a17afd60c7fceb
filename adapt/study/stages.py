"""Stages shared by `rgbx demo` and `rgbx loso`: render the world, train a base stack (with its
novelty monitor), drive an agent, rebuild the adapted model. Every stage leaves its result on
disk and is skipped when that result is already there, so an interrupted run resumes."""
from __future__ import annotations

import json
import shutil
import time as _time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from adapt.bank_files import BankSync
from adapt.config import DEFAULT_SCORE, AgentConfig, JobConfig
from adapt.errors import ConfigError
from adapt.novelty.base_fit import fit_base_monitor, load_base_monitor, model_monitor_config, monitor_splits
from adapt.novelty.monitor import MonitorConfig
from detector.checkpoint import load_models
from detector.model import RGBXDetector, resolve_device
from detector.train_base import train_base
from memory.store import Store
from scenarios.paired import PairedDataset
from scenarios.world import render_dataset
from detector import files

Log = Callable[[str], None]
Progress = Callable[[int, int, str], None]



class Stages:
    """Times named stages and reports them as they start and end."""

    def __init__(self, log: Log | None = None):
        self.log = log or (lambda line: None)
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        self.log(f"[{name}] ...")
        t0 = _time.perf_counter()
        yield
        self.seconds[name] = round(_time.perf_counter() - t0, 2)
        self.log(f"[{name}] done in {self.seconds[name]:.1f} s")


def ensure_world(root: Path, scenes, per_scene: int, size: int, modality: str, seed: int, splits: dict,
                 progress: Progress | None = None) -> PairedDataset:
    """The rendered stills (train/val/test of every scene), rendered once."""
    root = Path(root)
    if not (root / "annotations.json").is_file():
        render_dataset(root, list(scenes), per_scene, size=size, modality=modality, seed=seed, splits=splits,
                       progress=progress, force=True)
    return PairedDataset(root)


def agent_config(plan, labels: str) -> AgentConfig:
    """The agent of a LOSO plan: its trigger sizes, the job's label source, seed, epochs and the
    plan's other job fields."""
    own = sorted(set(plan.job) & {"labels", "seed", "epochs", "init_from"})
    if own:  # the plan has fields of its own for these: two places would disagree
        raise ConfigError(f"LOSO plan {plan.name!r}: job overrides {own} are set by the plan's own fields")
    return AgentConfig(trigger_frames=plan.trigger_frames, min_frames=min(plan.min_frames, plan.trigger_frames),
                       min_span_s=plan.min_span_s, unknown_set=plan.unknown_set,
                       job=JobConfig.from_dict({"labels": labels, "seed": plan.seed, "epochs": plan.job_epochs,
                                                "init_from": plan.job_init_from, **plan.job}))


def plan_world(plan, root: Path, progress: Progress | None = None) -> PairedDataset:
    """The stills of a LOSO plan (scenarios.loso.LosoPlan), rendered once."""
    return ensure_world(root, plan.scenes, plan.per_scene, plan.size, plan.modality, plan.seed, plan.splits, progress)


def ensure_base(ds, out: Path, preset: str, exclude: str | None = None, score: str = DEFAULT_SCORE,
                branches_from: Path | None = None, device: str = "auto", progress: Progress | None = None,
                stage: Callable[[str, str], None] | None = None, max_epochs: int | None = None,
                hysteresis: dict | None = None) -> Path:
    """A trained base stack with its monitor at ``out`` (trained unless already complete).

    ``branches_from``: reuse the two single-modal detectors of another base run (the paper
    protocol: detectors saw every scene, fusion sets and classifier did not). ``max_epochs`` caps
    the detector and fusion-set stages (small plans); ``hysteresis`` overrides the monitor's k/n/m
    and smoothing. A monitor fitted with another score or hysteresis is refitted (seconds; the
    detectors are kept)."""
    out = Path(out)
    if "score" in (hysteresis or {}):
        raise ConfigError("hysteresis overrides may not set the score (it has its own argument)")
    monitor = MonitorConfig.from_dict({"score": score, **(hysteresis or {})})  # a plan's typo: one clear line
    if (out / "model.json").is_file() and (out / "monitor.json").is_file():
        # compared as fitted: the base fit fills in the model's feature columns
        if load_base_monitor(out).config == model_monitor_config(load_models(out, resolve_device("cpu")), monitor):
            return out
    if branches_from is not None:
        src, dst = Path(branches_from) / "stages", out / "stages"
        dst.mkdir(parents=True, exist_ok=True)
        for name in ("rgb.safetensors", "rgb.json", "x.safetensors", "x.json"):
            if not (dst / name).exists():
                shutil.copyfile(src / name, dst / name)
    if not (out / "model.json").is_file():
        monitor_splits(ds, set(ds.scenes) - {exclude})  # the monitor's splits, before an hour of training
        train_base(ds, out, preset=preset, exclude_scene=exclude, device=device, progress=progress, stage=stage,
                   max_epochs=max_epochs)
    model = load_models(out, resolve_device(device))
    fit_base_monitor(model, out, ds, monitor)
    return out


def adapted_model(models_dir: Path, agent_dir: Path, device: str = "auto") -> RGBXDetector:
    """The base model plus every active set and the newest grown classifier in the agent's bank."""
    model = load_models(models_dir, resolve_device(device))
    sync = BankSync(model, load_base_monitor(models_dir))
    with Store.open(agent_dir, create=False, readonly=True) as store:
        sync.sync(store, force=True)
    model.eval()
    return model


def cached_json(path: Path, compute: Callable[[], dict]) -> dict:
    """A stage result: read it when present, else compute and write it atomically."""
    path = Path(path)
    if path.is_file():
        return json.loads(path.read_text())
    result = compute()
    write_json(path, result)
    return result


def write_json(path: Path, obj) -> None:
    """JSON written atomically (temp file + rename), so a reader never sees half a file."""
    files.write_json(path, obj, indent=1, default=str)
