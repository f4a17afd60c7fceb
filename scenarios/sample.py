"""The in-memory sample every reader yields, so models and the agent never see a file format."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DEFAULT_CLASSES = ("person", "car", "bicycle")


@dataclass
class Sample:
    """One co-registered RGB-X pair with its labels.

    rgb: HxWx3 uint8 in RGB order. x: HxW uint8 (thermal or gated, one channel).
    boxes: (N, 4) float32, xyxy in pixels. labels: (N,) int64, 0-based index into the
    dataset's ``class_names``. ``labelled`` is False for a pair that has no label file at all
    (as opposed to a labelled pair with no objects).
    """

    name: str
    rgb: np.ndarray
    x: np.ndarray
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    labels: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    scene: str | None = None
    labelled: bool = True
    image_id: int | None = None
    drive: str | None = None
    frame_index: int | None = None
    track_ids: np.ndarray | None = None
    time: float | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(height, width)."""
        return self.rgb.shape[0], self.rgb.shape[1]
