"""The agent's typed config: saved in the agent's store so a restarted agent behaves the same."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from adapt.errors import ConfigError, strict_kwargs

LABEL_SOURCES = ("gt", "pseudo", "import", "none")
# Default novelty score, chosen from `rgbx monitor eval` evidence (docs/results/README.md, "Novelty"): Mahalanobis
# on the frame vector's style statistics beat msp/energy on every tiny and demo model measured.
DEFAULT_SCORE = "mahalanobis"
ADAPT_MODES = ("inline", "worker", "off")
RUNTIMES = ("torch", "onnx")  # what runs the frame loop's networks (jobs always train on torch)
META_KEY = "agent_config"  # where an agent's config lives in its store's meta table
JOB_MODULES = ("set", "xnorm")


@dataclass
class JobConfig:
    """How an adaptation job labels, trains and gates a new fusion set."""

    labels: str = "gt"  # gt | pseudo | import | none (none: buffer only, never train)
    # Pseudo-labels: detections of the fallback set above this score; 0.3 gave the best F1 against
    # the drives' ground truth (a higher one keeps so few boxes that a set learns to miss the rest;
    # docs/results/loso.md).
    pseudo_threshold: float = 0.3
    pseudo_stable: bool = True  # keep a pseudo box only if a same-class box overlaps in a neighbour frame
    pseudo_iou: float = 0.5
    holdout_fraction: float = 0.25  # last part of the candidate in time: the gate's frames
    # Early stopping on a block of its own before the gate's, with holdout_gap frames dropped between
    # train, that block and the gate's: a drive's neighbouring frames are near copies, and a set
    # chosen on the gate's own frames enters the gate with a head start (docs/results/gate.md). A
    # buffer too short to keep a third of its frames for training after the blocks and gaps uses
    # the tail for both (logged; val_fraction 0: always).
    val_fraction: float = 0.15
    holdout_gap: int = 8
    # the new set must beat the held-out mAP@0.5 of the fallback and of the unknown-scene set by more than:
    gate_margin: float = 0.0
    # A win must hold over the held-out frames, not only on their sum: the lower end of the paired
    # bootstrap interval (this level, ``gate_draws`` resamples of the held-out frames, seeded) of
    # new - rival must exceed gate_margin; a gap inside the interval is a tie and a tie keeps what
    # the agent has (the same rule as every report's "tie"). None compares point values, the older
    # rule, which landed sets that won the tail inside its noise and lost on the test stills
    # (docs/results/gate.md).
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
    # After an accepted "xnorm" module: train it again by the same recipe on every buffered frame
    # (the gate's tail too) and bank that; the gate judged the recipe on frames it never trained
    # on. The demo plan's: its job trains on half of a 150-frame buffer (docs/results/exposure.md).
    refit: bool = False
    # How many epochs the refit's X normalisation trains: "val", the gated fit's best epoch on the
    # early-stopping block; "tail", once the gate has decided, the best epoch of one more fit on
    # every frame before the gate's tail, early stopping on that tail (more frames to choose on
    # than the block between; one fit more). "val": in snow, where the block chose 3 epochs, the
    # tail chose 2 and val stills moved by 0.002 (docs/results/exposure.md).
    refit_epochs: str = "val"
    # At most this many batches an epoch in each of the job's fits (a new shuffled cut each
    # epoch), so a job's time stops growing with its buffer; None: every batch (`rgbx agent-bench
    # --max-batches` measures what it saves).
    max_batches: int | None = None
    # Epochs without a better early-stopping block before the X normalisation's fit stops (its
    # best epoch is kept either way; at max epochs or more it never stops early).
    xnorm_patience: int = 4
    # With module "xnorm", a fresh x-passthrough set (thermal alone through the fused head) carrying
    # the trained normalisation is one more candidate on the early-stopping block, for scenes where
    # the RGB branch carries no signal (snow, fog). Off: the buffer ranked it first in snow and the
    # val stills 0.025 lower (docs/results/exposure.md, "The module holds what was fitted").
    xnorm_x_only: bool = False
    # With module "xnorm", start the X normalisation's fit from the buffer's BatchNorm statistics
    # mixed in by this prior. Off: on val 1.0 tied the job, 0.5 lost (docs/results/exposure.md).
    xnorm_prior: float | None = None

    def __post_init__(self) -> None:  # a bad value fails here, not as a cryptic error deep in a job
        if self.module not in JOB_MODULES:
            raise ConfigError(f"job module must be one of {', '.join(JOB_MODULES)}, got {self.module!r}")
        if self.labels not in LABEL_SOURCES:
            raise ConfigError(f"label source must be one of {', '.join(LABEL_SOURCES)}, got {self.labels!r}")
        if self.epochs is not None and self.epochs < 1:
            raise ConfigError(f"job epochs must be >= 1 (or None for the preset's), got {self.epochs}")
        if self.max_batches is not None and (isinstance(self.max_batches, bool) or not isinstance(self.max_batches, int)
                                             or self.max_batches < 1):
            raise ConfigError(f"job max_batches must be a whole number >= 1 (or None: every batch), got {self.max_batches!r}")
        if isinstance(self.xnorm_patience, bool) or not isinstance(self.xnorm_patience, int) or self.xnorm_patience < 1:
            raise ConfigError(f"job xnorm_patience must be a whole number >= 1, got {self.xnorm_patience!r}")
        if self.refit_epochs not in ("val", "tail"):
            raise ConfigError(f"job refit_epochs must be 'val' or 'tail', got {self.refit_epochs!r}")
        if not isinstance(self.xnorm_x_only, bool):
            raise ConfigError(f"job xnorm_x_only must be true or false, got {self.xnorm_x_only!r}")
        if self.xnorm_prior is not None and (isinstance(self.xnorm_prior, bool) or not isinstance(self.xnorm_prior, (int, float))
                                             or not 0.0 < self.xnorm_prior <= 1.0):
            raise ConfigError(f"job xnorm_prior must be in (0, 1] (or None), got {self.xnorm_prior!r}")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ConfigError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        if not 0.0 <= self.val_fraction < 1.0 - self.holdout_fraction:
            raise ConfigError(f"val_fraction must be in [0, 1 - holdout_fraction), got {self.val_fraction}")
        if self.holdout_gap < 0:
            raise ConfigError(f"holdout_gap must be >= 0 frames, got {self.holdout_gap}")
        if not isinstance(self.init_from, str) or not self.init_from:
            raise ConfigError(f"init_from must be 'nearest', 'fallback' or a set name, got {self.init_from!r}")
        if self.gate_level is not None and not 0.0 < self.gate_level < 1.0:
            raise ConfigError(f"gate_level must be in (0, 1) or None (point values), got {self.gate_level}")
        if self.gate_draws < 1:
            raise ConfigError(f"gate_draws must be >= 1, got {self.gate_draws}")
        if not 0.0 <= self.pseudo_threshold <= 1.0:
            raise ConfigError(f"pseudo_threshold must be in [0, 1], got {self.pseudo_threshold}")

    @classmethod
    def from_dict(cls, d: dict) -> "JobConfig":
        """A job's saved parameters; unknown keys are refused."""
        return cls(**strict_kwargs(cls, d, "job config"))


@dataclass
class AgentConfig:
    """Routing and trigger policy of the driving agent (the novelty score, its threshold and the
    hysteresis k/n/m live with the monitor, which is saved beside the models)."""

    fallback: str = "agnostic"  # the set used while a frame is unknown or the classifier unsure
    # The set for frames the monitor calls unknown. "x-adapter" (the fusion block trained with the
    # RGB input zeroed, in every base stack) keeps an RGB branch that may never have seen the scene
    # out of the detections; on the road it beat the fused fallback on unseen night and fog
    # (docs/results/unknown-set.md). None = the fallback.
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
        """A saved agent config; unknown keys are refused (strict, as every rgbx config)."""
        d = strict_kwargs(cls, d, "agent config")
        job = JobConfig.from_dict(d.pop("job", None) or {})
        return cls(**d, job=job)

    @classmethod
    def saved_in(cls, store) -> "AgentConfig | None":
        """The config an agent saved in its store (memory.store.Store), None when none was."""
        saved = store.meta_get(META_KEY)
        return cls.from_dict(saved) if saved else None

    def save_in(self, store) -> None:
        store.meta_set(META_KEY, self.to_dict())
