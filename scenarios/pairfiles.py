"""Shared machinery of the file-based readers: a reader only lists its pairs (paths, labels,
scene); decoding, box checks, class lookup and --skip-bad bookkeeping live here once."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

from scenarios.dataset import ItemInfo, PairDataset
from scenarios.errors import DataError
from scenarios.imageio import load_pair
from scenarios.labels import Objects, boxes_in_image, read_scene_csv, resolve
from scenarios.sample import Sample


@dataclass(frozen=True)
class PairFiles:
    """Where one pair lives. ``objects`` is None for a pair without any label file."""

    info: ItemInfo
    rgb: Path
    x: Path
    objects: Objects | None = None


class SkipBadIteration:
    """Iteration that, with ``skip_bad``, skips a pair whose load raises DataError and records
    it through ``record_skip`` (random access with load(i) still raises)."""

    skip_bad: bool
    skipped: list[tuple[str, str]]

    def record_skip(self, name: str, reason: str) -> None:
        if (name, reason) not in self.skipped:
            self.skipped.append((name, reason))

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            try:
                yield self.load(i)
            except DataError as err:
                if not self.skip_bad:
                    raise
                self.record_skip(self.infos[i].name, str(err))


class FilePairDataset(SkipBadIteration, PairDataset):
    """Base of the readers of real formats.

    Problems found while indexing (missing partner, malformed label file, unknown class) raise
    DataError at open, or with ``skip_bad`` drop the pair and record it in ``skipped``.
    Problems that need the pixels (unreadable image, size mismatch, box outside the image) raise
    from ``load(i)``; iteration with ``skip_bad`` skips and records those too."""

    rgb_bits = 8
    x_bits = 8

    def __init__(self, root: Path, skip_bad: bool = False) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"dataset folder not found: {self.root}")
        self.skip_bad = skip_bad
        self.skipped: list[tuple[str, str]] = []
        self.entries: list[PairFiles] = []
        self.infos: list[ItemInfo] = []
        self.class_names: list[str] = []

    # -- indexing -------------------------------------------------------------------------
    def _collect(self, items: Iterable[tuple[str, Callable[[], PairFiles]]]) -> None:
        """Build entries from (name, make) where make() may raise DataError for that pair."""
        for name, make in items:
            try:
                entry = make()
                if entry.objects is not None:
                    resolve(entry.objects, self.class_names)  # unknown classes fail at open
            except DataError as e:
                if not self.skip_bad:
                    raise
                self.record_skip(name, str(e))
                continue
            self.entries.append(entry)
        self.infos = [e.info for e in self.entries]

    def side_scenes(self) -> dict[str, str]:
        """Optional ROOT/scenes.csv (name,scene) that any format may carry."""
        path = self.root / "scenes.csv"
        self.scene_rows = read_scene_csv(path) if path.is_file() else {}
        return self.scene_rows

    @property
    def unmatched_scene_rows(self) -> list[str]:
        """scenes.csv names that match no pair read (a typo, or an image that is gone)."""
        indexed = {e.info.name for e in self.entries} | {name for name, _ in self.skipped}
        return sorted(set(getattr(self, "scene_rows", {})) - indexed)

    # -- decoding -------------------------------------------------------------------------
    def load(self, i: int) -> Sample:
        e = self.entries[i]
        rgb, x = load_pair(e.rgb, e.x, self.rgb_bits, self.x_bits)
        inf = e.info
        sample = Sample(name=inf.name, rgb=rgb, x=x, scene=inf.scene, image_id=inf.image_id,
                        drive=inf.drive, frame_index=inf.frame_index,
                        labelled=e.objects is not None)
        if e.objects is not None:
            sample.boxes = boxes_in_image(e.objects, rgb.shape[0], rgb.shape[1])
            sample.labels = resolve(e.objects, self.class_names)
        return sample

def missing_partner(have: Path, want_dir: Path, name: str) -> DataError:
    """The one message for a pair whose other image is absent."""
    return DataError(f"missing partner image: {have} has no {name}.* in {want_dir}")


def pair_paths(name: str, rgbs: dict[str, Path], xs: dict[str, Path], rgb_dir: Path,
               x_dir: Path) -> tuple[Path, Path]:
    """Both files of pair NAME from the two folder listings, or the missing-partner error."""
    if name not in rgbs:
        raise missing_partner(xs[name], rgb_dir, name)
    if name not in xs:
        raise missing_partner(rgbs[name], x_dir, name)
    return rgbs[name], xs[name]
