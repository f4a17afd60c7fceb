"""Generic folder of pairs (MSRS, LLVIP and anything laid out like them):

    ROOT/rgb/NAME.ext  +  ROOT/{thermal,x,ir,gated}/NAME.ext     (first folder present wins)
    ROOT/labels/NAME.txt (YOLO, with labels/classes.txt) or ROOT/labels/NAME.xml (VOC)
    ROOT/scenes.csv (name,scene), optional

A pair without a label file is unlabelled, not an error. Another label folder (MSRS ships
labels_rgb/ and labels_thermal/ beside the fusion labels/) is chosen with ``labels=``."""
from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Sequence

from scenarios.dataset import ItemInfo
from scenarios.errors import DataError
from scenarios.imageio import list_images
from scenarios.labels import names_in, parse_each, parse_voc, parse_yolo, read_class_list, take
from scenarios.pairfiles import FilePairDataset, PairFiles, pair_paths

X_DIRS = ("thermal", "x", "ir", "gated")
CLASS_FILE = "classes.txt"
# label format -> file suffix in the label folder
LABEL_SUFFIX = {"yolo": ".txt", "voc": ".xml"}


def x_dir_of(root: Path) -> Path | None:
    """The X folder of a pair folder, or None."""
    return next((root / d for d in X_DIRS if (root / d).is_dir()), None)


def label_files(label_dir: Path, suffix: str) -> dict[str, Path]:
    if not label_dir.is_dir():
        return {}
    return {p.stem: p for p in sorted(label_dir.glob(f"*{suffix}")) if p.name != CLASS_FILE}


def detect_label_format(label_dir: Path) -> str:
    """'yolo' or 'voc' from what the label folder holds ('yolo' when it holds nothing)."""
    found = [fmt for fmt, suf in LABEL_SUFFIX.items() if label_files(label_dir, suf)]
    if len(found) > 1:
        raise DataError(f"{label_dir} holds both .txt and .xml labels; pick --format yolo or voc")
    return found[0] if found else "yolo"


def is_folder(root: Path) -> bool:
    return (root / "rgb").is_dir() and x_dir_of(root) is not None


class FolderDataset(FilePairDataset):
    """Reader of the generic pair folder (see module doc)."""

    def __init__(self, root: Path, label_format: str | None = None, labels: str = "labels",
                 class_names: Sequence[str] | None = None, skip_bad: bool = False) -> None:
        super().__init__(root, skip_bad)
        rgb_dir, x_dir = self.root / "rgb", x_dir_of(self.root)
        if not rgb_dir.is_dir() or x_dir is None:
            raise DataError(f"not a pair folder (want rgb/ and one of {', '.join(X_DIRS)}/): "
                            f"{self.root}")
        label_dir = self.root / labels
        if labels != "labels" and not label_dir.is_dir():
            raise DataError(f"label folder not found: {label_dir}")
        self.label_format = label_format or detect_label_format(label_dir)
        if self.label_format not in LABEL_SUFFIX:
            raise DataError(f"unknown label format {self.label_format!r} for {self.root}")
        self.label_dir, self.x_dir = label_dir, x_dir
        files = label_files(label_dir, LABEL_SUFFIX[self.label_format])
        if not files and (found := detect_label_format(label_dir)) != self.label_format:
            raise DataError(f"{label_dir} holds no {LABEL_SUFFIX[self.label_format]} labels "
                            f"but {LABEL_SUFFIX[found]} ones: use --format {found}")
        self.class_names = self._class_list(files, class_names)
        if self.label_format == "yolo":
            parsed = parse_each(files, partial(parse_yolo, class_names=self.class_names))
        else:
            parsed = parse_each(files, parse_voc)
            self.class_names = self.class_names or names_in(parsed)
        rgbs, xs = list_images(rgb_dir), list_images(x_dir)
        scenes = self.side_scenes()

        def make(name: str) -> PairFiles:
            rgb, x = pair_paths(name, rgbs, xs, rgb_dir, x_dir)
            info = ItemInfo(name, scene=scenes.get(name))
            return PairFiles(info, rgb, x, take(parsed, name))

        names = sorted(set(rgbs) | set(xs))
        orphans = sorted(set(files) - set(names))
        self._collect([(n, partial(make, n)) for n in names])
        for n in orphans:  # a label file with no image at all: say so rather than ignore it
            err = DataError(f"label file without an image pair: {files[n]}")
            if not skip_bad:
                raise err
            self.record_skip(n, str(err))

    def _class_list(self, files: dict[str, Path], given: Sequence[str] | None) -> list[str]:
        """Given names, else label_dir/classes.txt, else [] (VOC then uses the names it finds;
        YOLO labels without a class list are an error)."""
        if given:
            return list(given)
        class_file = self.label_dir / CLASS_FILE
        if class_file.is_file():
            return read_class_list(class_file)
        if self.label_format == "yolo" and files:
            raise DataError(f"YOLO labels need a class list: {class_file} is missing")
        return []
