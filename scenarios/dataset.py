"""The dataset protocol every reader implements: index metadata cheaply, decode images lazily."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

from scenarios.sample import Sample


@dataclass(frozen=True)
class ItemInfo:
    """What is known of a pair without decoding its images (for splits, ordering, counts)."""

    name: str
    scene: str | None = None
    drive: str | None = None
    frame_index: int | None = None
    split: str | None = None
    image_id: int | None = None


class PairDataset:
    """Base class of all readers. Subclasses fill ``class_names`` and ``infos`` and implement
    ``load(i)``; everything else (len, iteration, scene lists, subsets) is shared here."""

    class_names: list[str]
    infos: list[ItemInfo]

    def load(self, i: int) -> Sample:  # pragma: no cover - abstract
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.infos)

    def __getitem__(self, i: int) -> Sample:
        return self.load(i)

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self.load(i)

    @property
    def scenes(self) -> list[str]:
        """Scene names present, in first-seen order."""
        return list(dict.fromkeys(inf.scene for inf in self.infos if inf.scene is not None))

    def indices(self, scenes: set[str] | None = None, split: str | None = None) -> list[int]:
        """Indices of items in the given scenes and split (None = any)."""
        return [
            i
            for i, inf in enumerate(self.infos)
            if (scenes is None or inf.scene in scenes) and (split is None or inf.split == split)
        ]
