"""Temporal logic over per-frame novelty scores: smoothing plus a known/unknown state machine.

Why: one odd frame (a glare, a tunnel) must not open a candidate for a new scene, and one long
stretch of new weather must open exactly ONE candidate, not one per flickering frame. So the state
enters "unknown" only after `k` of the last `n` frames are over threshold and leaves only after `m`
consecutive frames under it; the two transitions are emitted as events ("enter", "exit").

The threshold is compared with the SMOOTHED score (smoothing="none" compares the raw score).
"""
from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import asdict, dataclass, fields
from typing import Any, Callable, Iterable

import numpy as np

from adapt.errors import ConfigError

KNOWN, UNKNOWN = "known", "unknown"
ENTER, EXIT = "enter", "exit"


def _smoother_none(prev: float | None, raw: float, history: deque, cfg: "HysteresisConfig") -> float:
    return raw


def _smoother_ema(prev: float | None, raw: float, history: deque, cfg: "HysteresisConfig") -> float:
    return raw if prev is None else cfg.alpha * raw + (1.0 - cfg.alpha) * prev


def _smoother_mean(prev: float | None, raw: float, history: deque, cfg: "HysteresisConfig") -> float:
    return float(np.mean(history))  # history already holds the last `window` raw scores


def _smoother_median(prev: float | None, raw: float, history: deque, cfg: "HysteresisConfig") -> float:
    return float(statistics.median(history))  # np.median's value without numpy's per-call overhead on a few floats


# name -> f(previous smoothed or None, raw, last `window` raw scores incl. this one, config).
# "median" is the default because it ignores one extreme frame: with "ema"/"mean" a single huge
# score (energy and mahalanobis are unbounded) stays over threshold for several frames and can
# reach k of n on its own.
SMOOTHERS: dict[str, Callable[..., float]] = {
    "none": _smoother_none,
    "ema": _smoother_ema,
    "mean": _smoother_mean,
    "median": _smoother_median,
}


@dataclass
class HysteresisConfig:
    """k of the last n frames over threshold -> unknown; m consecutive under -> known again.
    smoothing: "median" or "mean" of the last `window` raw scores, "ema" (weight `alpha` on the
    new frame) or "none"."""

    k: int = 5
    n: int = 8
    m: int = 5
    smoothing: str = "median"
    alpha: float = 0.5
    window: int = 5

    def __post_init__(self) -> None:
        if not (1 <= self.k <= self.n):
            raise ConfigError(f"hysteresis needs 1 <= k <= n, got k={self.k} n={self.n}")
        if self.m < 1:
            raise ConfigError(f"hysteresis needs m >= 1, got m={self.m}")
        if self.smoothing not in SMOOTHERS:
            raise ConfigError(f"unknown smoothing {self.smoothing!r}; choose from {sorted(SMOOTHERS)}")
        if not 0.0 < self.alpha <= 1.0:
            raise ConfigError(f"ema alpha must be in (0, 1], got {self.alpha}")
        if self.window < 1:
            raise ConfigError(f"smoothing window must be >= 1, got {self.window}")

    def hysteresis_fields(self) -> dict[str, Any]:
        """Only this class's fields (a subclass such as MonitorConfig carries more)."""
        return {f.name: getattr(self, f.name) for f in fields(HysteresisConfig)}


@dataclass(frozen=True)
class FrameStatus:
    """What the monitor says about one frame. `event` is "enter", "exit" or None; `segment` is the
    0-based id of the unknown segment this frame belongs to (None while known). On an "enter"
    event, `onset` is the index of the first over-threshold frame among the k that triggered it
    (so a caller keeping a short ring of recent frames can buffer the segment from its start)."""

    index: int
    raw: float
    smoothed: float
    over: bool
    state: str
    event: str | None
    segment: int | None
    onset: int | None = None


class Hysteresis:
    """Stateful per-stream tracker; call `step(score)` once per frame in time order."""

    def __init__(self, threshold: float, config: HysteresisConfig | None = None):
        if not np.isfinite(threshold):
            raise ValueError(f"hysteresis threshold must be finite, got {threshold}")
        self.threshold = float(threshold)
        self.config = HysteresisConfig(**(config or HysteresisConfig()).hysteresis_fields())
        self._smooth = SMOOTHERS[self.config.smoothing]
        self.reset()

    def reset(self) -> None:
        """Start a new stream (a new drive): known state, empty history."""
        self.index = 0
        self.state = KNOWN
        self.smoothed: float | None = None
        self.flags: deque[bool] = deque(maxlen=self.config.n)
        self.history: deque[float] = deque(maxlen=self.config.window)
        self.under_run = 0
        self.segments_opened = 0

    def step(self, score: float) -> FrameStatus:
        raw = float(score)
        if not math.isfinite(raw):
            raise ValueError(f"novelty score of frame {self.index} is not finite: {score}")
        self.history.append(raw)
        self.smoothed = float(self._smooth(self.smoothed, raw, self.history, self.config))
        over = self.smoothed > self.threshold
        self.flags.append(over)
        event = onset = None
        if self.state == KNOWN:
            if sum(self.flags) >= self.config.k:
                onset = self.index - len(self.flags) + 1 + list(self.flags).index(True)
                self.state, event = UNKNOWN, ENTER
                self.segments_opened += 1
                self.under_run = 0
        else:
            self.under_run = 0 if over else self.under_run + 1
            if self.under_run >= self.config.m:
                self.state, event = KNOWN, EXIT
                self.flags.clear()  # re-entering needs k fresh flags, not the old segment's
        status = FrameStatus(
            index=self.index, raw=raw, smoothed=self.smoothed, over=bool(over), state=self.state,
            event=event, segment=self.segments_opened - 1 if self.state == UNKNOWN else None,
            onset=onset,
        )
        self.index += 1
        return status

    def run(self, scores: Iterable[float]) -> list[FrameStatus]:
        """Step through a whole sequence (continuing from the current state)."""
        return [self.step(s) for s in scores]

    # --- persistence, so an agent restarted mid-drive resumes the same state -----------------
    def to_state(self) -> dict[str, Any]:
        return {
            "threshold": self.threshold, "config": asdict(self.config), "index": self.index,
            "state": self.state, "smoothed": self.smoothed, "flags": list(self.flags),
            "history": list(self.history), "under_run": self.under_run,
            "segments_opened": self.segments_opened,
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "Hysteresis":
        h = cls(state["threshold"], HysteresisConfig(**state["config"]))
        h.index, h.state, h.smoothed = int(state["index"]), state["state"], state["smoothed"]
        h.flags.extend(bool(f) for f in state["flags"])
        h.history.extend(float(x) for x in state["history"])
        h.under_run, h.segments_opened = int(state["under_run"]), int(state["segments_opened"])
        return h


def segments(statuses: Iterable[FrameStatus]) -> list[tuple[int, int]]:
    """(first, end) frame indices of each unknown segment, end exclusive: `first` is the frame of
    the "enter" event, `end` the frame of the "exit" event (or one past the last frame when the
    stream ends while unknown)."""
    out: list[tuple[int, int]] = []
    start = None
    last = -1
    for s in statuses:
        last = s.index
        if s.event == ENTER:
            start = s.index
        elif s.event == EXIT and start is not None:
            out.append((start, s.index))
            start = None
    if start is not None:
        out.append((start, last + 1))
    return out
