"""FLIR aligned (the RGB-thermal subset of FLIR ADAS with RGB cropped onto the thermal view):

    ROOT/JPEGImages/FLIR_XXXXX_PreviewData.jpeg   thermal
    ROOT/JPEGImages/FLIR_XXXXX_RGB.jpg            RGB
    ROOT/annotations/*.json or ROOT/*.json         COCO boxes (one file per split: train.json ...)

The json names one image of each pair (``file_name``, or ``file_name_ir`` / ``file_name_rgb``);
the other is found by the name rules in NAME_RULES, or through ROOT/rgb_to_thermal_vid_map.json
({rgb file: thermal file}, FLIR ADAS v2's video pairs, with the RGB files in the folder named like
the thermal one with "thermal" -> "rgb"). A per-image ``scene`` field or ROOT/scenes.csv gives
scenes; the json's file stem (or its folder, for coco.json) is the split.

Without any json, the release's own VOC labels are read instead: ROOT/Annotations/
FLIR_XXXXX_PreviewData.xml (one file for both images) with split lists align_<split>.txt in
ROOT or ROOT/ImageSets/Main."""
from __future__ import annotations

from functools import partial
from pathlib import Path

from scenarios.dataset import ItemInfo
from scenarios.errors import DataError
from scenarios.imageio import inside
from scenarios.labels import (CocoFile, coco_objects, names_in, parse_each, parse_voc, read_coco,
                              read_json, read_name_list, take)
from scenarios.pairfiles import FilePairDataset, PairFiles, missing_partner

# (thermal suffix, RGB suffix): both names of one FLIR aligned frame
NAME_RULES = (("_PreviewData.jpeg", "_RGB.jpg"),)
PAIR_MAP = "rgb_to_thermal_vid_map.json"
THERMAL_KEYS = ("file_name_ir", "file_name_thermal")
RGB_KEYS = ("file_name_rgb",)


def is_flir(root: Path) -> bool:
    jpeg = root / "JPEGImages"
    return (root / PAIR_MAP).is_file() or (
        jpeg.is_dir() and any(jpeg.glob(f"*{NAME_RULES[0][0]}")))


def annotation_files(root: Path) -> list[Path]:
    """COCO jsons of a FLIR folder, in a stable order."""
    found = sorted((root / "annotations").glob("*.json")) + sorted(root.glob("*.json"))
    found += sorted(root.glob("*thermal*/coco.json"))
    return [p for p in found if p.name != PAIR_MAP]


def frame_name(file_name: str) -> str:
    """The frame both files share: FLIR_00002 for FLIR_00002_PreviewData.jpeg / _RGB.jpg / .xml."""
    stem = Path(file_name).stem
    for suffix in (Path(s).stem for rule in NAME_RULES for s in rule):
        if stem.endswith(suffix):
            return stem[: -len(suffix)]
    return stem


def split_name(path: Path) -> str:
    return path.parent.name if path.name == "coco.json" else path.stem


class FlirDataset(FilePairDataset):
    """Reader of FLIR aligned (see module doc)."""

    def __init__(self, root: Path, split: str | None = None, annotations: Path | None = None,
                 skip_bad: bool = False) -> None:
        super().__init__(root, skip_bad)
        files = [Path(annotations)] if annotations else annotation_files(self.root)
        if files:
            self._read_coco(files, split)
        elif (self.root / "Annotations").is_dir():
            self._read_voc(split)
        else:
            raise DataError(f"no FLIR labels in {self.root} (want a COCO json in annotations/, "
                            f"the root or *thermal*/, or VOC xml in Annotations/)")
        names = [e.info.name for e in self.entries]
        if len(set(names)) != len(names):
            raise DataError(f"the same frame is listed twice in the labels of {self.root}")

    def _read_coco(self, files: list[Path], split: str | None) -> None:
        if split is not None:
            files = [p for p in files if split in split_name(p)]
        if not files:
            raise DataError(f"no COCO json for FLIR split {split!r} in {self.root}")
        pair_map = self.root / PAIR_MAP
        mapping = read_json(pair_map) if pair_map.is_file() else {}
        if not isinstance(mapping, dict):
            raise DataError(f"malformed pair map: {pair_map} (want {{rgb file: thermal file}})")
        self.thermal_to_rgb = {str(v): str(k) for k, v in mapping.items()}
        cocos = [read_coco(p) for p in files]
        self.class_names = list(dict.fromkeys(
            n for c in cocos for _, n in sorted(c.categories.items())))
        scenes = self.side_scenes()
        items = []
        for coco in cocos:
            for im in coco.images:
                name = frame_name(str(im.get("file_name", im.get("id"))))
                items.append((name, partial(self._coco_entry, coco, im, scenes)))
        self._collect(items)

    def _read_voc(self, split: str | None) -> None:
        split_of = {}
        for lst in sorted(self.root.glob("align_*.txt")) + sorted(
                (self.root / "ImageSets" / "Main").glob("align_*.txt")):
            split_of.update(dict.fromkeys(map(frame_name, read_name_list(lst)),
                                          lst.stem.removeprefix("align_")))
        xmls = {frame_name(p.name): p for p in sorted((self.root / "Annotations").glob("*.xml"))}
        if split is not None:
            xmls = {n: p for n, p in xmls.items() if split_of.get(n) == split}
        parsed = parse_each(xmls, parse_voc)
        self.class_names = names_in(parsed)
        scenes, jpeg = self.side_scenes(), self.root / "JPEGImages"
        thermal_suffix, rgb_suffix = NAME_RULES[0]

        def make(name: str) -> PairFiles:
            thermal, rgb = jpeg / f"{name}{thermal_suffix}", jpeg / f"{name}{rgb_suffix}"
            if not thermal.is_file():
                raise DataError(f"missing image: {thermal} (labelled in {xmls[name]})")
            if not rgb.is_file():
                raise missing_partner(thermal, jpeg, rgb.stem)
            info = ItemInfo(name, scene=scenes.get(name), split=split_of.get(name))
            return PairFiles(info, rgb, thermal, take(parsed, name))

        self._collect([(n, partial(make, n)) for n in xmls])

    def _dirs(self, coco: CocoFile, rgb: bool) -> list[Path]:
        dirs = [coco.path.parent, self.root / "JPEGImages", self.root]
        if rgb:
            here = coco.path.parent
            dirs.insert(0, here.with_name(here.name.replace("thermal", "rgb")))
        return dirs

    def _find(self, rel: str, coco: CocoFile, rgb: bool) -> Path | None:
        return next((p for d in self._dirs(coco, rgb) if (p := inside(d, rel, coco.path, self.root)).is_file()), None)

    def _names(self, im: dict, coco: CocoFile) -> tuple[str, str]:
        """(thermal, RGB) file names of one json image record."""
        thermal = next((im[k] for k in THERMAL_KEYS if k in im), None)
        rgb = next((im[k] for k in RGB_KEYS if k in im), None)
        fname = str(im.get("file_name", ""))
        for t_suf, r_suf in NAME_RULES:
            if fname.endswith(t_suf):
                thermal = thermal or fname
            elif fname.endswith(r_suf):
                rgb = rgb or fname
            if thermal and not rgb and thermal.endswith(t_suf):
                rgb = thermal[: -len(t_suf)] + r_suf
            if rgb and not thermal and rgb.endswith(r_suf):
                thermal = rgb[: -len(r_suf)] + t_suf
        thermal = thermal or fname
        if not rgb and Path(thermal).name in self.thermal_to_rgb:
            rgb = str(Path(thermal).parent / self.thermal_to_rgb[Path(thermal).name])
        if not thermal or not rgb:
            raise DataError(f"image {im.get('id')} in {coco.path}: cannot tell its thermal and "
                            f"RGB files from {fname!r}")
        return thermal, rgb

    def _coco_entry(self, coco: CocoFile, im: dict, scenes: dict[str, str]) -> PairFiles:
        thermal, rgb = self._names(im, coco)
        t_path, r_path = self._find(thermal, coco, False), self._find(rgb, coco, True)
        name = frame_name(thermal)
        if t_path is None:
            raise DataError(f"missing image: {thermal} (listed in {coco.path})")
        if r_path is None:
            raise missing_partner(t_path, self._dirs(coco, True)[0], Path(rgb).stem)
        image_id = int(im["id"])
        objs = coco_objects(coco, image_id) if coco.has_annotations else None
        info = ItemInfo(name, scene=im.get("scene") or scenes.get(name),
                        split=split_name(coco.path), image_id=image_id)
        return PairFiles(info, r_path, t_path, objs)
