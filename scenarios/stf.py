"""Seeing Through Fog (DENSE, CVPR 2020), RGB + gated:

    ROOT/cam_stereo_left/NAME.tiff      12-bit RGB   (or cam_stereo_left_lut/NAME.png, 8-bit)
    ROOT/gated_full_acc_rect/NAME.tiff  10-bit gated (or gated_full_acc_rect8/NAME.png, 8-bit)
    ROOT/gt_labels/cam_left_labels_TMP/NAME.txt   KITTI-style boxes in RGB pixels
    ROOT/splits/<split>_<scene>.txt or <scene>.txt  lines "drive,frame" (NAME = drive_frame)

High-bit images become uint8 by dropping low bits (12 -> >>4, 10 -> >>2). STF's gated camera is
not co-registered with the RGB one: point ``x_dir`` at gated frames warped into the RGB view
(e.g. by the dataset's tools/ProjectionTools/Gated2RGB); unregistered sizes are a size-mismatch
DataError rather than silently wrong boxes. A name in several split lists takes the scene of the
most specific list (test_dense_fog_day over test_dense_fog)."""
from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Sequence

from scenarios.dataset import ItemInfo
from scenarios.errors import DataError
from scenarios.imageio import list_images
from scenarios.labels import Objects, parse_kitti, read_name_list
from scenarios.pairfiles import FilePairDataset, PairFiles, pair_paths

# candidate folders -> stored bit depth, first present wins
RGB_DIRS = {"cam_stereo_left": 12, "cam_stereo_left_lut": 8}
X_DIRS = {"gated_full_acc_rect": 10, "gated_full_acc_rect8": 8}
LABEL_DIR = "gt_labels/cam_left_labels_TMP"
STF_CLASSES = ("PassengerCar", "Pedestrian", "RidableVehicle", "LargeVehicle", "Vehicle",
               "Obstacle")
IGNORE = ("DontCare",)
GROUP_SUFFIX = "_is_group"  # STF marks boxes around groups; counted as their base class
SPLITS = ("train", "val", "test")


def _first_dir(root: Path, table: dict[str, int]) -> str | None:
    return next((d for d in table if (root / d).is_dir()), None)


def is_stf(root: Path) -> bool:
    return _first_dir(root, RGB_DIRS) is not None and _first_dir(root, X_DIRS) is not None


def read_splits(folder: Path) -> tuple[dict[str, str], dict[str, str]]:
    """({name: scene}, {name: split}) from STF split lists; 'all.txt' carries no scene."""
    scene_of, split_of = {}, {}
    lists = sorted(folder.glob("*.txt")) if folder.is_dir() else []
    for path in sorted(lists, key=lambda p: len(p.stem)):  # more specific lists win
        head, _, tail = path.stem.partition("_")
        split, scene = (head, tail) if head in SPLITS else (None, path.stem)
        for name in read_name_list(path):
            if scene and scene != "all":
                scene_of[name] = scene
            if split:
                split_of[name] = split
    return scene_of, split_of


def parse_stf_labels(path: Path) -> Objects:
    objs = parse_kitti(path, IGNORE)
    names = tuple(n.removesuffix(GROUP_SUFFIX) for n in objs.names)
    return Objects(names, objs.boxes, objs.source)


class StfDataset(FilePairDataset):
    """Reader of Seeing Through Fog (see module doc)."""

    def __init__(self, root: Path, split: str | None = None, rgb_dir: str | None = None,
                 x_dir: str | None = None, rgb_bits: int | None = None,
                 x_bits: int | None = None, labels: str = LABEL_DIR,
                 class_names: Sequence[str] = STF_CLASSES, skip_bad: bool = False) -> None:
        super().__init__(root, skip_bad)
        rgb_dir = rgb_dir or _first_dir(self.root, RGB_DIRS)
        x_dir = x_dir or _first_dir(self.root, X_DIRS)
        if rgb_dir is None or x_dir is None or not (self.root / x_dir).is_dir():
            raise DataError(f"not a Seeing Through Fog folder (want one of "
                            f"{', '.join(RGB_DIRS)} and of {', '.join(X_DIRS)}): {self.root}")
        self.rgb_bits = rgb_bits or RGB_DIRS.get(rgb_dir, 8)
        self.x_bits = x_bits or X_DIRS.get(x_dir, 8)
        self.class_names = list(class_names)
        rgbs, xs = list_images(self.root / rgb_dir), list_images(self.root / x_dir)
        label_dir = self.root / labels
        scene_of, split_of = read_splits(self.root / "splits")
        scene_of = {**scene_of, **self.side_scenes()}

        def make(name: str) -> PairFiles:
            rgb, x = pair_paths(name, rgbs, xs, self.root / rgb_dir, self.root / x_dir)
            txt = label_dir / f"{name}.txt"
            drive, _, frame = name.rpartition("_")
            info = ItemInfo(name, scene=scene_of.get(name), split=split_of.get(name),
                            drive=drive or None,
                            frame_index=int(frame) if frame.isdigit() else None)
            objs = parse_stf_labels(txt) if txt.is_file() else None
            return PairFiles(info, rgb, x, objs)

        names = sorted(set(rgbs) | set(xs))
        if split is not None:
            names = [n for n in names if split_of.get(n) == split]
        self._collect([(n, partial(make, n)) for n in names])
