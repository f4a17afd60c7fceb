"""The table of dataset formats and ``open_dataset``: one entry per format (how to detect it,
how to open it), so adding a format is adding a row, not another elif.

Detection (``format="auto"``) tries the rows in table order and takes the first that matches:
coco (annotations.json + rgb/ + x/), flir (JPEGImages/*_PreviewData.* or
rgb_to_thermal_vid_map.json), m3fd (Vis/ + Ir/), stf (cam_stereo_left*/ + gated*/), then the
generic pair folder (rgb/ + thermal|x|ir|gated/) as voc when its label folder holds .xml files,
else yolo."""
from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from scenarios.dataset import PairDataset
from scenarios.errors import DataError
from scenarios.pairfiles import SkipBadIteration
from scenarios.sample import Sample


@dataclass(frozen=True)
class Format:
    """One row of the table: the reader class (imported lazily, so a format whose module is
    missing or broken does not break the others), a detector, and fixed constructor options."""

    name: str
    target: str  # "module:Class"
    detect: Callable[[Path], bool]
    options: Mapping[str, Any] = field(default_factory=dict)
    about: str = ""

    @property
    def reader(self) -> type[PairDataset]:
        module, cls = self.target.split(":")
        return getattr(importlib.import_module(module), cls)


def _has_dirs(*names: str) -> Callable[[Path], bool]:
    return lambda root: all((root / n).is_dir() for n in names)


def _detect_coco(root: Path) -> bool:
    return (root / "annotations.json").is_file() and _has_dirs("rgb", "x")(root)


def _detect(module: str, func: str) -> Callable[[Path], bool]:
    return lambda root: getattr(importlib.import_module(module), func)(root)


def _detect_folder(kind: str) -> Callable[[Path], bool]:
    def detect(root: Path) -> bool:
        from scenarios.folder import detect_label_format, is_folder

        return is_folder(root) and detect_label_format(root / "labels") == kind

    return detect


FORMATS: dict[str, Format] = {
    f.name: f
    for f in (
        Format("coco", "scenarios.paired:PairedDataset", _detect_coco,
               about="rgbx paired-COCO: rgb/, x/, annotations.json with per-image scene"),
        Format("flir", "scenarios.flir:FlirDataset", _detect("scenarios.flir", "is_flir"),
               about="FLIR aligned: COCO json on thermal frames + thermal->RGB name mapping"),
        Format("m3fd", "scenarios.m3fd:M3fdDataset", _detect("scenarios.m3fd", "is_m3fd"),
               about="M3FD: Vis/, Ir/, Annotation/*.xml (VOC), meta/<scene>_<split>.txt"),
        Format("stf", "scenarios.stf:StfDataset", _detect("scenarios.stf", "is_stf"),
               about="Seeing Through Fog: 12-bit RGB, 10-bit gated tiff, KITTI labels, splits/"),
        Format("voc", "scenarios.folder:FolderDataset", _detect_folder("voc"),
               {"label_format": "voc"}, about="pair folder with VOC xml labels"),
        Format("yolo", "scenarios.folder:FolderDataset", _detect_folder("yolo"),
               {"label_format": "yolo"}, about="pair folder with YOLO txt labels + classes.txt"),
    )
}


def detect_format(path: Path) -> str:
    """Name of the first format in FORMATS whose detector accepts path."""
    root = Path(path)
    if not root.is_dir():
        raise DataError(f"dataset folder not found: {root}")
    for fmt in FORMATS.values():
        if fmt.detect(root):
            return fmt.name
    raise DataError(f"unrecognised dataset layout: {root} (formats: {', '.join(FORMATS)})")


def open_dataset(path: Path | str, format: str = "auto", skip_bad: bool = False,
                 classes: Sequence[str] | None = None,
                 class_map: Mapping[str, str | None] | None = None, **kw: Any) -> PairDataset:
    """Open a dataset folder in any registered format.

    classes: target class list; labels are re-indexed into it BY NAME (so MSRS' person,
      bicycle, car reads into DEFAULT_CLASSES person, car, bicycle).
    class_map: renames {dataset name: target name}, or None to drop that class's boxes.
    A dataset class that is neither in ``classes`` nor mapped is a DataError (with skip_bad,
    the pairs that contain it are skipped instead). Other keyword options go to the reader
    (e.g. ``labels="labels_rgb"`` for the pair folder, ``split="train"``)."""
    root = Path(path)
    name = detect_format(root) if format == "auto" else format
    if name not in FORMATS:
        raise DataError(f"unknown dataset format {name!r} (known: auto, {', '.join(FORMATS)})")
    fmt = FORMATS[name]
    options = {**fmt.options, **kw}
    options["skip_bad"] = skip_bad
    reader = fmt.reader
    accepted = inspect.signature(reader).parameters
    if not any(p.kind is p.VAR_KEYWORD for p in accepted.values()):
        extra = sorted(set(options) - set(accepted))
        if extra:
            raise DataError(f"format {name!r} has no option {extra[0]!r} (reading {root})")
    ds = reader(root, **options)
    ds.format_name = name
    if classes is not None or class_map:
        ds = ClassMapped(ds, classes, class_map or {}, skip_bad)
    return ds


class ClassMapped(SkipBadIteration, PairDataset):
    """A dataset whose labels are re-indexed by name into a target class list."""

    def __init__(self, base: PairDataset, classes: Sequence[str] | None,
                 class_map: Mapping[str, str | None], skip_bad: bool = False) -> None:
        self.base, self.skip_bad, self._skipped = base, skip_bad, []
        renamed = [class_map.get(n, n) for n in base.class_names]
        self.class_names = list(classes) if classes is not None else list(
            dict.fromkeys(n for n in renamed if n is not None))
        index = {n: i for i, n in enumerate(self.class_names)}
        # source index -> target index; -1 drops the box, -2 marks a class with no target
        self.table = np.array([-1 if t is None else index.get(t, -2) for t in renamed], np.int64)
        self.unknown = [base.class_names[i] for i in np.flatnonzero(self.table == -2)]
        if self.unknown and not skip_bad:
            raise DataError(f"class {self.unknown[0]!r} of {getattr(base, 'root', 'dataset')} is "
                            f"not in the target classes ({', '.join(self.class_names)}); map it "
                            f"with class_map (None drops it)")
        self.infos = base.infos
        self.format_name = getattr(base, "format_name", None)
        self.root = getattr(base, "root", None)

    @property
    def skipped(self) -> list[tuple[str, str]]:
        return getattr(self.base, "skipped", self._skipped)

    def load(self, i: int) -> Sample:
        s = self.base.load(i)
        if len(s.labels):
            target = self.table[s.labels]
            if (target == -2).any():
                bad = self.base.class_names[int(s.labels[np.argmax(target == -2)])]
                raise DataError(f"{s.name}: class {bad!r} is not in the target classes")
            keep = target >= 0
            s.boxes, s.labels = s.boxes[keep], target[keep]
            if s.track_ids is not None:
                s.track_ids = s.track_ids[keep]
        return s

