"""Frame sources for the agent: a drive spec rendered on the fly, or a folder in frame order."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

from scenarios.dataset import PairDataset
from scenarios.drive import DriveSpec, iter_drive
from scenarios.readers import open_dataset
from scenarios.sample import Sample

DEFAULT_FPS = 10.0  # stream time for folders whose frames carry none


@dataclass
class Source:
    """An ordered stream of samples with a name and (when known) a length."""

    name: str
    total: int | None
    frames: Iterator[Sample]
    class_names: list[str]


def frame_order(ds: PairDataset) -> list[int]:
    """Indices in stream order: (drive, frame_index) when the reader knows them, else file name."""
    def key(i: int):
        inf = ds.infos[i]
        return (inf.drive or "", inf.frame_index if inf.frame_index is not None else -1, inf.name)

    return sorted(range(len(ds)), key=key)


def _timed(ds: PairDataset, order: Sequence[int]) -> Iterator[Sample]:
    for k, i in enumerate(order):
        s = ds.load(i)
        if s.time is None:
            s.time = k / DEFAULT_FPS
        if s.frame_index is None:
            s.frame_index = k
        yield s


def open_source(drive: str | Path | None = None, source: str | Path | None = None,
                classes: Sequence[str] | None = None, fmt: str = "auto") -> Source:
    """Exactly one of ``drive`` (a spec file) or ``source`` (a dataset folder in any format)."""
    if (drive is None) == (source is None):
        raise ValueError("give exactly one of a drive spec or a source folder")
    if drive is not None:
        spec = DriveSpec.load(drive)
        return Source(spec.name, spec.frames, iter_drive(spec), list(spec.classes))
    ds = open_dataset(source, fmt, classes=classes)
    order = frame_order(ds)
    return Source(Path(source).name, len(order), _timed(ds, order), list(ds.class_names))


def spec_source(spec: DriveSpec) -> Source:
    return Source(spec.name, spec.frames, iter_drive(spec), list(spec.classes))
