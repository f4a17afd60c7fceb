"""Shared fixtures. Keep them generic (other test files may use them).

Thread limits first: on a shared 2-core machine a multi-threaded OpenBLAS spins against the
other processes (LedoitWolf on 576-d features measured 7.6 s with 2 threads vs 0.08 s with 1),
so every BLAS, OpenMP and torch pool runs single-threaded here and in subprocesses (env vars
are inherited)."""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import shutil  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

try:
    from threadpoolctl import threadpool_limits  # scikit-learn's dependency

    threadpool_limits(1)
except ImportError:  # pragma: no cover
    pass
torch.set_num_threads(1)

SIZE = 64  # image size of the agent world (frames and model)
CLASSES = ("person", "car", "bicycle")
KNOWN = ("day", "night")


@dataclass
class AgentWorld:
    """A tiny world for agent tests: an untrained detector with a fitted novelty monitor."""

    root: Path
    models: Path  # base models dir (sets agnostic, x-adapter, day, night; monitor; replay) - read only
    known: Path  # paired folder of day/night drive frames (train / val splits by drive)
    stills: Path  # paired folder of day/night/fog stills (train / test splits)
    class_names: list[str]
    size: int = SIZE

    def copy_models(self, dest: Path) -> Path:
        """A private copy for a test that writes into (or breaks) the models dir."""
        return Path(shutil.copytree(self.models, dest))


def _known_drives(out: Path, drives: int = 32, per_scene: int = 3) -> Path:
    """Day and night frames of many short drives (one street each); the first half of the
    drives is the train split, the second half val, so calibration sees unseen streets."""
    from scenarios.drive import drive_from_segments, iter_drive
    from scenarios.paired import write_paired

    def gen():
        for k in range(drives):
            spec = drive_from_segments(f"known{k}", [(s, per_scene) for s in KNOWN], seed=100 + k, size=SIZE)
            yield from iter_drive(spec)

    n = drives * per_scene * len(KNOWN)
    return write_paired(out, gen(), CLASSES, splits=("train" if i < n // 2 else "val" for i in range(n)), total=n)


@pytest.fixture(scope="session")
def agent_world(tmp_path_factory) -> AgentWorld:
    """Untrained tiny detector (quality does not matter for agent plumbing tests) + a
    Mahalanobis monitor: with a random backbone it separates fog from day/night frames (fog
    drive frames score about 3x the calibrated threshold), where max-softmax does not."""
    from adapt.novelty.base_fit import fit_base_monitor
    from adapt.novelty.monitor import MonitorConfig
    from detector.checkpoint import save_models
    from detector.model import RGBXDetector
    from scenarios.paired import PairedDataset
    from scenarios.world import render_dataset

    root = tmp_path_factory.mktemp("agent_world")
    known = _known_drives(root / "known")
    stills = render_dataset(root / "stills", ["day", "night", "fog"], 12, size=SIZE, seed=3,
                            splits={"train": 0.5, "test": 0.5}, classes=CLASSES)
    torch.manual_seed(0)
    model = RGBXDetector.from_preset("tiny", list(CLASSES), scenes=list(KNOWN), image_size=SIZE)
    for name in ("agnostic", "x-adapter", *KNOWN):
        model.add_set(name)
    models = save_models(model, root / "models")
    # tpr 0.99: 96 validation frames from unseen streets; day drive frames then stay under it
    fit_base_monitor(model, models, PairedDataset(known), MonitorConfig(score="mahalanobis", tpr=0.99))
    return AgentWorld(root, models, known, stills, list(CLASSES))


# ---- a driven agent -------------------------------------------------------------------------
DRIVE_SEGMENTS = (("day", 30), ("fog", 40), ("day", 30))


def agent_config(**job):
    """Small trigger sizes for tests; job overrides go to JobConfig (default: 1 epoch and a gate
    margin of -1, so an untrained model's set is accepted)."""
    from adapt.config import AgentConfig, JobConfig

    return AgentConfig(trigger_frames=30, min_frames=10, min_span_s=1.0,
                       job=JobConfig(**{"gate_margin": -1.0, "epochs": 1, **job}))


@pytest.fixture(scope="session")
def drive_frames() -> list:
    """The samples of drive day(30) -> fog(40) -> day(30), rendered once."""
    from scenarios.drive import drive_from_segments, iter_drive

    return list(iter_drive(drive_from_segments("d", list(DRIVE_SEGMENTS), seed=0, size=SIZE)))


@dataclass
class DrivenAgent:
    dir: Path  # agent dir after the drive (closed); copy it before writing: see agent_copy
    models: Path
    results: list  # FrameResult per frame
    summary: dict


@pytest.fixture(scope="session")
def queued_agent(agent_world, drive_frames, tmp_path_factory) -> DrivenAgent:
    """The drive streamed through an Agent in worker mode: its jobs are queued, never run."""
    from adapt.agent.runtime import Agent
    from adapt.agent.sources import Source

    d = tmp_path_factory.mktemp("queued") / "agent"
    ag = Agent(agent_world.models, d, agent_config(), adapt="worker", device="cpu")
    results = []
    try:
        summary = ag.run(Source("d", len(drive_frames), iter(drive_frames), agent_world.class_names),
                         on_frame=results.append)
    finally:
        ag.close()
    return DrivenAgent(d, agent_world.models, results, summary)


@pytest.fixture
def agent_copy(queued_agent, tmp_path) -> Path:
    """A private copy of the queued agent's directory (store, blobs, jobs)."""
    return Path(shutil.copytree(queued_agent.dir, tmp_path / "agent"))
