"""Label and side-file parsers shared by all readers (VOC xml, YOLO txt, KITTI txt, class lists,
scene csv, name lists), so each format module only says where its files are.

Parsers return ``Objects``: class NAMES and boxes, not indices; names are resolved to indices
once, by ``resolve``, against the dataset's class list."""
from __future__ import annotations

import csv
import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from scenarios.errors import DataError

# A box may stick out of the image by this many pixels (annotation tools round outwards and
# VOC coordinates are 1-based); it is then clipped. Anything further out is a DataError.
BOX_TOLERANCE_PX = 1.0


@dataclass(frozen=True)
class Objects:
    """Boxes of one label file: xyxy, in pixels or (normalized=True) in fractions of W and H."""

    names: tuple[str, ...]
    boxes: np.ndarray  # (N, 4) float32 xyxy
    source: Path
    normalized: bool = False

    def __len__(self) -> int:
        return len(self.names)


def _objects(names: list[str], boxes: list, source: Path, normalized: bool = False) -> Objects:
    arr = np.asarray(boxes, np.float32).reshape(-1, 4)
    if not np.isfinite(arr).all():  # NaN passes every range check below
        raise DataError(f"{source}: a box has a non-finite coordinate ({arr[~np.isfinite(arr).all(1)][0].tolist()})")
    return Objects(tuple(names), arr, Path(source), normalized)


def _read_text(path: Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"unreadable label file: {path} ({e.__class__.__name__})") from None


def parse_voc(path: Path) -> Objects:
    """Pascal VOC xml: every <object> with <name> and <bndbox> xmin/ymin/xmax/ymax (pixels)."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise DataError(f"malformed VOC xml: {path} ({e})") from None
    if root.tag != "annotation":
        raise DataError(f"malformed VOC xml: {path} (root is <{root.tag}>, not <annotation>)")
    names, boxes = [], []
    for k, obj in enumerate(root.iter("object")):
        name = (obj.findtext("name") or "").strip()
        bb = obj.find("bndbox")
        try:
            if not name or bb is None:
                raise ValueError("no <name> or <bndbox>")
            boxes.append([float(bb.findtext(t)) for t in ("xmin", "ymin", "xmax", "ymax")])
        except (TypeError, ValueError) as e:
            raise DataError(f"malformed VOC xml: {path} (object {k}: {e})") from None
        names.append(name)
    return _objects(names, boxes, path)


def _parse_rows(path: Path, kind: str, row, normalized: bool = False) -> Objects:
    """Whitespace-separated label lines through ``row(fields) -> (name, xyxy) | None``;
    row raises ValueError for a malformed line and LookupError for an unknown class id."""
    names, boxes = [], []
    for ln, line in enumerate(_read_text(path).splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        try:
            parsed = row(fields)
        except ValueError as e:
            raise DataError(f"malformed {kind}: {path} line {ln} ({e})") from None
        except LookupError as e:
            raise DataError(f"unknown class id {e.args[0]} in {path} line {ln}") from None
        if parsed is not None:
            names.append(parsed[0])
            boxes.append(parsed[1])
    return _objects(names, boxes, path, normalized)


def _need(fields: list[str], n: int, exact: bool) -> None:
    if len(fields) < n or (exact and len(fields) != n):
        raise ValueError(f"{len(fields)} fields, want {'' if exact else 'at least '}{n}")


def parse_yolo(path: Path, class_names: Sequence[str]) -> Objects:
    """YOLO txt: one ``cls cx cy w h`` per line, normalised to [0, 1]; cls indexes class_names."""

    def row(fields: list[str]):
        _need(fields, 5, exact=True)
        cls, (cx, cy, w, h) = int(fields[0]), (float(v) for v in fields[1:])
        if not 0 <= cls < len(class_names):
            raise LookupError(f"{cls} (of {len(class_names)} classes)")
        return class_names[cls], [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]

    return _parse_rows(path, "YOLO txt", row, normalized=True)


def parse_kitti(path: Path, ignore: Sequence[str] = ("DontCare",)) -> Objects:
    """KITTI-style txt: ``type trunc occl alpha left top right bottom ...`` (>= 8 fields)."""

    def row(fields: list[str]):
        _need(fields, 8, exact=False)
        box = [float(v) for v in fields[4:8]]
        return None if fields[0] in ignore else (fields[0], box)

    return _parse_rows(path, "KITTI txt", row)


def read_class_list(path: Path) -> list[str]:
    """classes.txt: one name per line, or ``index name`` lines (as MSRS ships them)."""
    names = []
    for ln, line in enumerate(_read_text(path).splitlines(), 1):
        parts = line.split(maxsplit=1)
        if not parts:
            continue
        if len(parts) == 2 and parts[0].isdigit():
            if int(parts[0]) != len(names):
                raise DataError(f"malformed class list: {path} line {ln} (index {parts[0]} "
                                f"out of order)")
            parts = parts[1:]
        names.append(parts[0].strip())
    if not names or len(set(names)) != len(names):
        raise DataError(f"malformed class list: {path} (empty or duplicate names)")
    return names


def read_scene_csv(path: Path) -> dict[str, str]:
    """scenes.csv with header ``name,scene`` -> {name: scene} (name without extension)."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise DataError(f"unreadable scene csv: {path} ({e})") from None
    if rows and not {"name", "scene"} <= set(rows[0]):
        raise DataError(f"malformed scene csv: {path} (header must have name,scene)")
    out = {}
    for k, row in enumerate(rows, 2):
        name, scene = (row.get("name") or "").strip(), (row.get("scene") or "").strip()
        if not name or not scene:
            raise DataError(f"malformed scene csv: {path} line {k} (empty name or scene)")
        out[Path(name).stem] = scene
    return out


def read_name_list(path: Path) -> list[str]:
    """A split/scene list: one sample name per line (extension and commas-as-underscores
    normalised: STF writes ``drive,frame``)."""
    return [
        Path(line.strip().replace(",", "_")).stem
        for line in _read_text(path).splitlines()
        if line.strip()
    ]


def resolve(objs: Objects, class_names: Sequence[str]) -> np.ndarray:
    """Class names -> int64 indices into class_names; DataError naming file and class."""
    index = {n: i for i, n in enumerate(class_names)}
    try:
        return np.array([index[n] for n in objs.names], np.int64)
    except KeyError as e:
        raise DataError(
            f"unknown class {e.args[0]!r} in {objs.source} (known: {', '.join(class_names)})"
        ) from None


def boxes_in_image(objs: Objects, height: int, width: int,
                   tol: float = BOX_TOLERANCE_PX) -> np.ndarray:
    """Pixel xyxy boxes checked against the image (within ``tol`` px, then clipped)."""
    b = objs.boxes.astype(np.float32).copy()
    if objs.normalized:
        b *= np.array([width, height, width, height], np.float32)
    if len(b) == 0:
        return b.reshape(0, 4)
    if not np.isfinite(b).all():
        raise DataError(f"non-finite box coordinate in {objs.source}")
    limit = np.array([width, height, width, height], np.float32) + tol
    outside = (b[:, :2] < -tol).any(axis=1) | (b > limit).any(axis=1)
    if outside.any():
        k = int(np.argmax(outside))
        raise DataError(f"box {k} {b[k].round(1).tolist()} outside the {width}x{height} image "
                        f"(tolerance {tol:g} px) in {objs.source}")
    np.clip(b, 0, [width, height, width, height], out=b)
    empty = (b[:, 2] <= b[:, 0]) | (b[:, 3] <= b[:, 1])
    if empty.any():
        k = int(np.argmax(empty))
        raise DataError(f"empty or inverted box {k} {b[k].round(1).tolist()} in {objs.source}")
    return b


@dataclass(frozen=True)
class CocoFile:
    """A COCO detection json: category names by id, image records, annotations by image id."""

    path: Path
    categories: dict[int, str]
    images: list[dict]
    annotations: dict[int, list[dict]]
    has_annotations: bool


def read_json(path: Path):
    """Any json side file; DataError naming the file when it does not parse."""
    try:
        return json.loads(_read_text(path))
    except json.JSONDecodeError as e:
        raise DataError(f"malformed json: {path} ({e})") from None


def read_coco(path: Path) -> CocoFile:
    """Parse a COCO json; file-level problems are DataErrors here, per-image ones in
    ``coco_objects`` (so --skip-bad can drop one image, not the whole file)."""
    data = read_json(path)
    try:
        cats = {int(c["id"]): str(c["name"]) for c in data.get("categories", [])}
        images = list(data["images"])
        ids = {int(im["id"]) for im in images}
        anns: dict[int, list[dict]] = {}
        for a in data.get("annotations", []):
            anns.setdefault(int(a["image_id"]), []).append(a)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise DataError(f"malformed COCO json: {path} ({e.__class__.__name__}: {e})") from None
    stray = sorted(set(anns) - ids)
    if stray:
        raise DataError(f"malformed COCO json: {path} (annotation for unknown image id {stray[0]})")
    return CocoFile(Path(path), cats, images, anns, "annotations" in data)


def coco_objects(coco: CocoFile, image_id: int) -> Objects:
    """Objects of one image (bbox xywh -> xyxy pixels, category id -> name)."""
    names, boxes = [], []
    for a in coco.annotations.get(image_id, []):
        try:
            x, y, w, h = (float(v) for v in a["bbox"])
            cid = int(a["category_id"])
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(f"malformed annotation {a.get('id')} of image {image_id} in "
                            f"{coco.path} ({e})") from None
        if cid not in coco.categories:
            raise DataError(f"unknown category id {cid} in {coco.path} (image {image_id})")
        names.append(coco.categories[cid])
        boxes.append([x, y, x + w, y + h])
    return _objects(names, boxes, coco.path)


def parse_each(files: dict[str, Path], parse) -> dict[str, Objects | DataError]:
    """Parse every label file once, keeping a DataError in place of a bad one (so the class
    list can be gathered first and each bad file still fails, or is skipped, as its own pair)."""
    out: dict[str, Objects | DataError] = {}
    for name, path in files.items():
        try:
            out[name] = parse(path)
        except DataError as e:
            out[name] = e
    return out


def names_in(parsed: dict[str, Objects | DataError]) -> list[str]:
    """Class names in first-seen order over the parsed files (bad files ignored)."""
    seen: dict[str, None] = {}
    for objs in parsed.values():
        if isinstance(objs, Objects):
            seen.update(dict.fromkeys(objs.names))
    return list(seen)


def take(parsed: dict[str, Objects | DataError], name: str) -> Objects | None:
    """The pair's objects (None: no label file), raising its stored parse error."""
    objs = parsed.get(name)
    if isinstance(objs, DataError):
        raise objs
    return objs
