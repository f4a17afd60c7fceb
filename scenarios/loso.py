"""Leave-one-scene-out experiment definitions: which scenes, which is hidden, how much data, which
seeds. Data only; ``adapt.study.loso`` runs them.

Stills (train/val/test) and the drive are rendered from different seeds, so the frames the agent
adapts on are never the frames it is tested on.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from scenarios.drive import DriveSpec
from scenarios.errors import DataError
from scenarios.scenes import scene_names

PROTOCOLS = {
    "deploy": "the hidden scene is hidden from everything: both detectors, fusion sets, classifier",
    "paper": "the hidden scene is hidden from the fusion sets and the classifier only (detectors see it), as in "
             "the paper's unknown-scenes table",
}
DRIVE_SEED_OFFSET = 7919  # drives never share seeds with the stills


@dataclass(frozen=True)
class LosoPlan:
    """Sizes and seeds of one leave-one-scene-out study (one run per hidden scene)."""

    name: str
    preset: str  # detector preset (detector.config.PRESETS)
    scenes: tuple[str, ...] = ("day", "night", "overcast", "fog", "snow")
    per_scene: int = 200  # stills per scene, split below
    splits: dict = field(default_factory=lambda: {"train": 0.7, "val": 0.15, "test": 0.15})
    size: int = 128
    modality: str = "thermal"
    seed: int = 0
    known_frames: int = 60  # frames per known segment of the drive
    hidden_frames: int = 200  # frames of the hidden segment
    drive_fps: float = 10.0  # drive frame rate; the ego moves 10 m/s, so fewer fps = more road per frame
    protocol: str = "deploy"
    seeds: int = 1  # seeds of the adaptation arm (reported beside every figure)
    max_epochs: int | None = None  # cap on detector and fusion-set epochs (None: the preset's)
    # the agent's trigger (adapt.config.AgentConfig) and the job's epochs (None: the preset's)
    trigger_frames: int = 150
    min_frames: int = 60
    min_span_s: float = 3.0
    job_epochs: int | None = None
    job_init_from: str = "nearest"  # where the new set starts (adapt.config.JobConfig.init_from)
    job: dict = field(default_factory=dict)  # overrides of the job's other fields (adapt.config.JobConfig)
    unknown_set: str | None = "x-adapter"  # the set for frames the monitor calls unknown (AgentConfig.unknown_set)
    # novelty score of the agent's monitor (adapt.novelty.monitor.SCORES); the ranking of scores flips with
    # the backbone's quality, so a plan names the one its evidence supports
    novelty_score: str = "mahalanobis"
    hysteresis: dict = field(default_factory=dict)  # overrides of the monitor's k/n/m and smoothing

    def __post_init__(self) -> None:
        unknown = [s for s in self.scenes if s not in scene_names()]
        if unknown:
            raise DataError(f"LOSO plan {self.name!r}: unknown scene {unknown[0]!r} (known: {', '.join(scene_names())})")
        if self.protocol not in PROTOCOLS:
            raise DataError(f"LOSO protocol {self.protocol!r} unknown (choose from {', '.join(PROTOCOLS)})")

    def check_hidden(self, hidden: str) -> str:
        if hidden not in self.scenes:
            raise DataError(f"hidden scene {hidden!r} is not one of this plan's scenes ({', '.join(self.scenes)})")
        return hidden

    def known(self, hidden: str) -> list[str]:
        return [s for s in self.scenes if s != hidden]

    def drive(self, hidden: str) -> DriveSpec:
        """Two known scenes, then the hidden one, then back to the first known scene (as long as
        the others: leaving the unknown state takes the monitor's m known frames and more)."""
        k = self.known(self.check_hidden(hidden))
        segs = [(k[0], self.known_frames), (k[1 % len(k)], self.known_frames), (hidden, self.hidden_frames),
                (k[0], self.known_frames)]
        return DriveSpec.from_dict({
            "name": f"loso-{hidden}", "seed": self.seed + DRIVE_SEED_OFFSET, "size": self.size,
            "modality": self.modality, "fps": self.drive_fps, "segments": [{"scene": s, "frames": n} for s, n in segs]},
            f"LOSO drive for {hidden!r}")

    def with_(self, **changes) -> "LosoPlan":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)


PLANS: dict[str, LosoPlan] = {
    # Inside the test suite (tests/test_loso.py): small, seeded, a few minutes on 2 cores; a
    # plumbing test, its detectors are too weak for any mAP claim. Detector epochs capped at 8; the
    # trigger fires inside the 120-frame hidden segment. A quarter of the stills validate: the
    # gate's 2-point old-scene classifier limit needs 90 validation frames to resolve (one flip of
    # 45 is 2.2 points). With a weak RGB backbone the feature score beats max-softmax; its frame
    # scores are noisy, so leaving the unknown state takes 12 known frames in a row. Its jobs keep
    # the older job rules (point values, early stopping on the gate's tail): at this size the
    # interval gate rejects night's job inside its noise (docs/results/gate/regate.py), and the
    # tests of what a landed set does would test nothing. tests/test_job.py tests those rules.
    "tiny": LosoPlan("tiny", "tiny", scenes=("day", "night", "fog", "snow"), per_scene=120, known_frames=30,
                     splits={"train": 0.6, "val": 0.25, "test": 0.15},
                     hidden_frames=120, protocol="paper", max_epochs=8, trigger_frames=80, min_frames=40,
                     novelty_score="mahalanobis", hysteresis={"k": 6, "n": 10, "m": 12},
                     job={"gate_level": None, "val_fraction": 0.0, "holdout_gap": 0}),
    # The committed full run (docs/results/loso.md).
    # Novelty score from evidence on its own models (`rgbx monitor eval`, docs/results/README.md): Mahalanobis on
    # the frame vector's style statistics separates every held-out scene on validation stills
    # (docs/results/novelty-style.md) where max-softmax does not.
    # Drive at 2.5 fps (4 m of road per frame) and start the new set from the fallback: chosen on
    # the night VALIDATION stills among six variants of the night-hidden demo (fps, start set,
    # hidden frames), the only one whose gain's interval was above 0. One drive's consecutive
    # frames are too alike to train on; docs/results/demo-variants.md.
    # Its jobs train the X normalisation and a set on it (JobConfig.module "xnorm"): on the night
    # learning curve that module beat the fallback beyond its interval from one drive's 150
    # frames, where a set alone did not; an accepted one is refit on all the buffered frames
    # (chosen on the night val stills; docs/results/exposure.md).
    "demo": LosoPlan("demo", "demo", per_scene=300, known_frames=60, hidden_frames=220, drive_fps=2.5,
                     job_init_from="fallback", novelty_score="mahalanobis", hysteresis={"m": 15},
                     job={"module": "xnorm", "refit": True}),
}


def get_plan(name: str) -> LosoPlan:
    if name not in PLANS:
        raise DataError(f"unknown LOSO plan {name!r} (known: {', '.join(PLANS)})")
    return PLANS[name]
