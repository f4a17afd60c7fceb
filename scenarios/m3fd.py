"""M3FD detection set (TarDAL, CVPR 2022):

    ROOT/Vis/NAME.png  RGB      ROOT/Ir/NAME.png  infrared      ROOT/Annotation/NAME.xml  VOC
    ROOT/meta/<scene>_<split>.txt or <scene>.txt  name lists (scenes daytime, overcast, night,
    challenge, as in the lists used by common M3FD tooling); <split>.txt alone gives the split.

Both images of a frame share one VOC file. A frame without an xml is unlabelled."""
from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Sequence

from scenarios.dataset import ItemInfo
from scenarios.errors import DataError
from scenarios.imageio import list_images
from scenarios.labels import parse_voc, read_name_list
from scenarios.pairfiles import FilePairDataset, PairFiles, pair_paths

M3FD_CLASSES = ("People", "Car", "Bus", "Motorcycle", "Lamp", "Truck")
M3FD_SCENES = ("daytime", "overcast", "night", "challenge")
SPLITS = ("train", "val", "test", "trainval")
ANNOTATION_DIRS = ("Annotation", "Annotations")


def is_m3fd(root: Path) -> bool:
    return (root / "Vis").is_dir() and (root / "Ir").is_dir()


def read_lists(meta: Path, scenes: Sequence[str]) -> tuple[dict[str, str], dict[str, str]]:
    """({name: scene}, {name: split}) from the list files in meta/."""
    scene_of, split_of = {}, {}
    for path in sorted(meta.glob("*.txt")) if meta.is_dir() else []:
        head, _, tail = path.stem.partition("_")
        scene, split = (head, tail or None) if head in scenes else (None, path.stem)
        if scene is None and split not in SPLITS:
            continue
        for name in read_name_list(path):
            if scene:
                scene_of[name] = scene
            if split:
                split_of[name] = split
    return scene_of, split_of


class M3fdDataset(FilePairDataset):
    """Reader of M3FD (see module doc)."""

    def __init__(self, root: Path, split: str | None = None,
                 class_names: Sequence[str] = M3FD_CLASSES, scenes: Sequence[str] = M3FD_SCENES,
                 skip_bad: bool = False) -> None:
        super().__init__(root, skip_bad)
        if not is_m3fd(self.root):
            raise DataError(f"not an M3FD folder (want Vis/ and Ir/): {self.root}")
        self.class_names = list(class_names)
        ann_dir = next((self.root / d for d in ANNOTATION_DIRS if (self.root / d).is_dir()),
                       self.root / ANNOTATION_DIRS[0])
        vis, ir = list_images(self.root / "Vis"), list_images(self.root / "Ir")
        scene_of, split_of = read_lists(self.root / "meta", scenes)
        scene_of = {**scene_of, **self.side_scenes()}

        def make(name: str) -> PairFiles:
            rgb, x = pair_paths(name, vis, ir, self.root / "Vis", self.root / "Ir")
            xml = ann_dir / f"{name}.xml"
            info = ItemInfo(name, scene=scene_of.get(name), split=split_of.get(name))
            return PairFiles(info, rgb, x, parse_voc(xml) if xml.is_file() else None)

        names = sorted(set(vis) | set(ir))
        if split is not None:
            names = [n for n in names if split_of.get(n) == split]
        self._collect([(n, partial(make, n)) for n in names])
