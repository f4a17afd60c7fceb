"""The agent's typed config: saved in the agent's store so a restarted agent behaves the same."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

LABEL_SOURCES = ("gt", "pseudo", "import", "none")
# Default novelty score, chosen from `rgbx monitor eval` evidence (README, "Novelty"): Mahalanobis
# on the frame vector's style statistics beat msp/energy on every tiny and demo model measured.
DEFAULT_SCORE = "mahalanobis"
ADAPT_MODES = ("inline", "worker", "off")
JOB_MODULES = ("set", "xnorm")


@dataclass
class JobConfig:
    """How an adaptation job labels, trains and gates a new fusion set."""

    labels: str = "gt"  # gt | pseudo | import | none (none: buffer only, never train)
    # Pseudo-labels: detections of the fallback set above this score. Unbiased-teacher style
    # detectors use about 0.7; measured on the buffered frames of the demo-size LOSO (night and day
    # hidden, against the drive's ground truth, docs/results/loso.md) 0.3 gave the best F1
    # (night: precision 0.76 / recall 0.50; at 0.5 it was 0.98 / 0.21, and a set trained on so few
    # boxes learns to miss the rest).
    pseudo_threshold: float = 0.3
    pseudo_stable: bool = True  # keep a pseudo box only if a same-class box overlaps in a neighbour frame
    pseudo_iou: float = 0.5
    holdout_fraction: float = 0.25  # last part of the candidate in time: the gate's frames
    # Early stopping on a block of its own before the gate's, with holdout_gap frames dropped between
    # train, that block and the gate's: a drive's neighbouring frames are near copies, and a set
    # chosen on the gate's own frames enters the gate with a head start (deploy-snow LOSO: chosen on
    # the tail it led x-adapter there by +0.065 and lost 0.074 to it on the test stills; with this
    # split +0.009 and -0.035, docs/results/gate.md). A buffer too short to keep a third of its
    # frames for training after the blocks and gaps uses the tail for both (logged; val_fraction 0:
    # always).
    val_fraction: float = 0.15
    holdout_gap: int = 8
    # the new set must beat the held-out mAP@0.5 of the fallback and of the unknown-scene set by more than:
    gate_margin: float = 0.0
    # A win must hold over the held-out frames, not only on their sum: the lower end of the paired
    # bootstrap interval (this level, ``gate_draws`` resamples of the held-out frames, seeded) of
    # new - rival must exceed gate_margin; a gap inside the interval is a tie and a tie keeps what
    # the agent has (the same rule as every report's "tie"). None compares point values, the rule of
    # every job before 2026-12-14: on the deploy-snow LOSO it landed a set that won the tail by
    # +0.065 [-0.001, +0.13] over x-adapter and lost 0.065 on the test stills (docs/results/gate.md).
    gate_level: float | None = 0.95
    gate_draws: int = 200
    gate_max_cls_drop: float = 0.02  # old-scene classifier top-1 may drop at most this much
    # When the unknown-scene set beats the trained set and the fallback on the held-out tail, the
    # scene keeps it: a copy becomes the new set (the scene turns known, with the better detector).
    # Never with pseudo-labels (the unknown-scene set made them).
    adopt_unknown_set: bool = True
    epochs: int | None = None  # None: the preset's fusion_train.max_epochs
    # the new set starts as a copy of: "nearest" (the known set the classifier picked most often
    # for the buffered frames), "fallback" (the agent's fallback set), or a set name
    init_from: str = "nearest"
    seed: int = 0
    # What the job trains for the scene: "set" (a fusion set in front of the frozen detectors) or
    # "xnorm" (the X branch's BatchNorm affine trained on the buffer, carried by a copy of the
    # best set for it on the early-stopping block): a scene the X detector never saw lacks
    # features, not fusion (docs/results/exposure.md).
    module: str = "set"

    def __post_init__(self) -> None:  # a bad value fails here, not as a cryptic error deep in a job
        if self.module not in JOB_MODULES:
            raise ValueError(f"job module must be one of {', '.join(JOB_MODULES)}, got {self.module!r}")
        if self.labels not in LABEL_SOURCES:
            raise ValueError(f"label source must be one of {', '.join(LABEL_SOURCES)}, got {self.labels!r}")
        if self.epochs is not None and self.epochs < 1:
            raise ValueError(f"job epochs must be >= 1 (or None for the preset's), got {self.epochs}")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        if not 0.0 <= self.val_fraction < 1.0 - self.holdout_fraction:
            raise ValueError(f"val_fraction must be in [0, 1 - holdout_fraction), got {self.val_fraction}")
        if self.holdout_gap < 0:
            raise ValueError(f"holdout_gap must be >= 0 frames, got {self.holdout_gap}")
        if not isinstance(self.init_from, str) or not self.init_from:
            raise ValueError(f"init_from must be 'nearest', 'fallback' or a set name, got {self.init_from!r}")
        if self.gate_level is not None and not 0.0 < self.gate_level < 1.0:
            raise ValueError(f"gate_level must be in (0, 1) or None (point values), got {self.gate_level}")
        if self.gate_draws < 1:
            raise ValueError(f"gate_draws must be >= 1, got {self.gate_draws}")
        if not 0.0 <= self.pseudo_threshold <= 1.0:
            raise ValueError(f"pseudo_threshold must be in [0, 1], got {self.pseudo_threshold}")


@dataclass
class AgentConfig:
    """Routing and trigger policy of the driving agent (the novelty score, its threshold and the
    hysteresis k/n/m live with the monitor, which is saved beside the models)."""

    fallback: str = "agnostic"  # the set used while a frame is unknown or the classifier unsure
    # The set for frames the monitor calls unknown. "x-adapter" (the fusion block trained with the
    # RGB input zeroed, in every base stack) keeps an RGB branch that may never have seen the scene
    # out of the detections: on the road it lifted unseen night by +0.045 and unseen fog by +0.118
    # mAP@0.5 over the fused fallback (docs/results/unknown-set.md). None = the fallback.
    unknown_set: str | None = "x-adapter"
    min_confidence: float = 0.8  # route to a scene's set only this confident (misrouting is costly)
    trigger_frames: int = 150  # buffered frames that enqueue an adaptation job
    min_frames: int = 60  # a candidate that ends (scene left) with at least this many still adapts
    min_span_s: float = 3.0  # buffered frames must span this much stream time
    max_clusters: int = 3  # a buffer holding several new conditions is split (scikit-learn GMM)
    # Unknown frames that the classifier calls a scene a job made are more of that scene (its job
    # saw only the frames buffered up to the trigger): they reopen its candidate, and a job on
    # the grown buffer trains the scene's next version instead of another new scene.
    refine: bool = True
    job: JobConfig = field(default_factory=JobConfig)

    @property
    def unknown_route(self) -> str:
        """The set an unknown frame actually takes."""
        return self.unknown_set or self.fallback

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "AgentConfig":
        d = dict(d)
        job = JobConfig(**(d.pop("job", {}) or {}))
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known}, job=job)
