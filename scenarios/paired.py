"""The paired-COCO format: ``ROOT/rgb/NAME.png``, ``ROOT/x/NAME.png``, ``ROOT/annotations.json``.

It is what ``rgbx render`` writes and the one on-disk layout every part of the product can read
back. The writer streams samples (a drive may be long) into a temporary sibling folder and renames
it into place only when complete, so a crash never leaves a half dataset that looks whole.
"""
from __future__ import annotations

import collections
import json
import math
import reprlib
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import cv2
import numpy as np

from scenarios.dataset import ItemInfo, PairDataset
from scenarios.errors import DataError
from scenarios.files import atomic_folder
from scenarios.imageio import inside
from scenarios.sample import Sample

ANNOTATIONS = "annotations.json"
Progress = Callable[[int, int, str], None]
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]


# ----------------------------------------------------------------------------- writer


def _coco_image(sample: Sample, image_id: int, file_name: str, split: str | None) -> dict:
    h, w = sample.size
    img: dict[str, Any] = {"id": image_id, "file_name": file_name, "width": w, "height": h,
                           "scene": sample.scene}
    if split is not None:
        img["split"] = split
    if sample.drive is not None:
        img["drive"] = sample.drive
        img["frame_index"] = int(sample.frame_index)
        img["time"] = float(sample.time) if sample.time is not None else None
    return img


def _coco_annotations(sample: Sample, image_id: int, first_id: int) -> list[dict]:
    anns = []
    for k, (box, label) in enumerate(zip(sample.boxes, sample.labels)):
        x0, y0, x1, y1 = (float(v) for v in box)
        w, h = x1 - x0, y1 - y0
        ann = {"id": first_id + k, "image_id": image_id, "category_id": int(label) + 1,
               "bbox": [round(x0, 2), round(y0, 2), round(w, 2), round(h, 2)],
               "area": round(w * h, 2), "iscrowd": 0}
        if sample.track_ids is not None:
            ann["track_id"] = int(sample.track_ids[k])
        anns.append(ann)
    return anns


def _imwrite(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    # fast lossless settings: sensor noise defeats LZ matching, so run-length + Huffman at
    # level 1 is both the smallest and about twice as fast as the default (measured)
    if not cv2.imwrite(str(path), img, PNG_PARAMS):
        raise DataError(f"{path}: could not write image")


def check_out_dir(out: str | Path, force: bool = False) -> Path:
    """Refuse a non-empty ``out`` (unless ``force``) before anything is rendered."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise DataError(f"{out}: output directory is not empty (use --force to overwrite)")
    up = out.parent
    while not up.exists() and up != up.parent:
        up = up.parent
    if not up.is_dir():  # mkdir would fail after the first frame, not before
        raise DataError(f"{out}: cannot be created, {up} is a file")
    return out


def write_paired(out: str | Path, samples: Iterable[Sample], class_names: Sequence[str],
                 info: dict | None = None, splits: Iterable[str | None] | None = None,
                 total: int = 0, progress: Progress | None = None, force: bool = True) -> Path:
    """Write samples as a paired-COCO dataset at ``out`` atomically and return ``out``.

    ``splits`` yields one split name (or None) per sample, in step with ``samples``. Names are
    ``sample.name`` (must be unique). Everything goes to a temporary folder next to ``out`` and is
    renamed into place at the end; an existing ``out`` is replaced only then (and only if
    ``force``, otherwise it must be empty or absent).
    """
    out = check_out_dir(out, force)
    with atomic_folder(out) as tmp:
        (tmp / "rgb").mkdir()
        (tmp / "x").mkdir()
        images, annotations, seen = [], [], set()
        split_iter = iter(splits) if splits is not None else None
        for i, s in enumerate(samples):
            split = next(split_iter) if split_iter is not None else None
            file_name = f"{s.name}.png"
            if file_name in seen:
                raise DataError(f"{out}: duplicate sample name {reprlib.repr(s.name)}")
            seen.add(file_name)
            if s.x.ndim != 2 or s.rgb.shape[:2] != s.x.shape:
                raise DataError(f"{s.name}: rgb {s.rgb.shape} and x {s.x.shape} do not pair")
            _imwrite(tmp / "rgb" / file_name, s.rgb)
            _imwrite(tmp / "x" / file_name, s.x)
            image_id = i + 1
            images.append(_coco_image(s, image_id, file_name, split))
            annotations.extend(_coco_annotations(s, image_id, len(annotations) + 1))
            if progress is not None:
                progress(i + 1, total, s.scene or "")
        coco = {"info": dict(info or {}), "images": images, "annotations": annotations,
                "categories": [{"id": k + 1, "name": n} for k, n in enumerate(class_names)]}
        with open(tmp / ANNOTATIONS, "w") as f:
            json.dump(coco, f)
    return out


def _read_image(path: Path, grey: bool) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"{path}: unreadable image")
    if img.dtype != np.uint8:
        raise DataError(f"{path}: expected 8-bit image, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if grey:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else np.repeat(img[:, :, None], 3, 2)


MAX_SIDE = 16384  # pixels; a larger entry is a typo or an attack, and cv2 refuses such images anyway


def _whole(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) or isinstance(v, float) and v.is_integer()


def _coco_shape(coco: Any, ann_path: Path) -> tuple[list[dict], list[dict], list[dict]]:
    """(categories sorted by id, images, annotations) once the file's structure is checked: every
    section a list of objects, every category an id and a name, no image or category id twice (a
    duplicated image id would pool two images' boxes)."""
    if not isinstance(coco, dict):
        raise DataError(f"{ann_path}: not a COCO file (the top level is {type(coco).__name__}, not an object)")
    sections = {}
    for key, required in (("categories", True), ("images", True), ("annotations", False)):
        if key not in coco and required:
            raise DataError(f"{ann_path}: not a COCO file (missing '{key}')")
        part = coco.get(key, [])
        if not isinstance(part, list) or not all(isinstance(e, dict) for e in part):
            raise DataError(f"{ann_path}: '{key}' must be a list of objects")
        sections[key] = part
    for c in sections["categories"]:
        if "id" not in c or not isinstance(c.get("name"), str) or not c["name"]:
            raise DataError(f"{ann_path}: category {reprlib.repr(c)} needs an id and a non-empty name")
        if not _whole(c["id"]):
            raise DataError(f"{ann_path}: category id {reprlib.repr(c['id'])} is not a whole number")
    for key, what in (("categories", "category"), ("images", "image")):  # annotation ids key nothing
        ids = [e.get("id") for e in sections[key] if e.get("id") is not None]
        if any(isinstance(i, (dict, list)) for i in ids):
            raise DataError(f"{ann_path}: a {what} id is not a number or a string")
        dup = next((i for i, n in collections.Counter(ids).items() if n > 1), None)
        if dup is not None:
            raise DataError(f"{ann_path}: {what} id {reprlib.repr(dup)} is used twice")
    for a in sections["annotations"]:
        if any(isinstance(a.get(k), (dict, list)) for k in ("image_id", "category_id", "track_id")):
            raise DataError(f"{ann_path}: annotation {reprlib.repr(a.get('id'))} has an image, category or track id "
                            "that is not a number")
    cats = sorted(sections["categories"], key=lambda c: c["id"])
    return cats, sections["images"], sections["annotations"]


class PairedDataset(PairDataset):
    """Reader of the paired-COCO format (see module docstring).

    Validates the annotation file up front (json, categories, partner files, boxes inside the
    image) so a bad dataset fails at open with one line naming the file; image decoding (and the
    rgb-vs-x size check) happens lazily in ``load``. Items are ordered by (drive, frame_index)
    when present, else by file name. ``split`` keeps only images whose ``split`` field matches.
    """

    def __init__(self, root: str | Path, split: str | None = None, skip_bad: bool = False):
        self.root = Path(root)
        self.skip_bad = skip_bad  # an image entry that fails its checks is dropped and listed, not fatal
        self.skipped: list[tuple[str, str]] = []
        ann_path = self.root / ANNOTATIONS
        if not ann_path.is_file():
            raise DataError(f"{ann_path}: annotation file not found")
        try:
            with open(ann_path) as f:
                coco = json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DataError(f"{ann_path}: malformed json ({e})") from None
        cats, images, anns = _coco_shape(coco, ann_path)
        info = coco.get("info")
        self.info: dict = info if isinstance(info, dict) else {}
        self.class_names = [str(c["name"]) for c in cats]
        cat_index = {c["id"]: k for k, c in enumerate(cats)}

        by_image: dict[int, list[dict]] = {}
        for a in anns:
            by_image.setdefault(a.get("image_id"), []).append(a)
        records = []
        for img in images:
            if split is not None and img.get("split") != split:
                continue
            try:
                records.append(self._record(img, by_image.get(img.get("id"), []), cat_index, ann_path))
            except DataError as e:
                if not skip_bad:
                    raise
                self.skipped.append((str(img.get("file_name", img.get("id"))), str(e)))
        records.sort(key=lambda r: (r["drive"] is None, r["drive"] or "",
                                    r["frame_index"] if r["frame_index"] is not None else -1,
                                    r["file_name"]))
        self._records = records
        self.infos = [ItemInfo(name=r["name"], scene=r["scene"], drive=r["drive"],
                               frame_index=r["frame_index"], split=r["split"],
                               image_id=r["id"]) for r in records]

    def _record(self, img: dict, anns: list[dict], cat_index: dict, ann_path: Path) -> dict:
        try:
            file_name, w, h = str(img["file_name"]), int(img["width"]), int(img["height"])
        except KeyError as e:
            raise DataError(f"{ann_path}: image entry {reprlib.repr(img.get('id'))} lacks {e}") from None
        except (TypeError, ValueError, OverflowError):
            raise DataError(f"{ann_path}: image entry {reprlib.repr(img.get('id'))} has a width or height that is "
                            "not a whole number") from None
        if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE):
            raise DataError(f"{ann_path}: image entry {reprlib.repr(img.get('id'))} is {w}x{h}; sides must be 1..{MAX_SIDE}")
        for sub in ("rgb", "x"):
            p = inside(self.root / sub, file_name, ann_path, self.root)
            if not p.is_file():
                raise DataError(f"{p}: missing partner image for {file_name}")
        boxes, labels, tracks = [], [], []
        for a in anns:
            cid = a.get("category_id")
            if cid not in cat_index:
                raise DataError(f"{ann_path}: annotation {a.get('id')} of {file_name} has "
                                f"unknown category id {reprlib.repr(cid)}")
            try:
                x, y, bw, bh = (float(v) for v in a["bbox"])
            except (KeyError, TypeError, ValueError):
                raise DataError(f"{ann_path}: annotation {a.get('id')} of {file_name} has "
                                f"a malformed bbox") from None
            tol = 0.5  # rounding of stored coordinates
            if not all(math.isfinite(v) for v in (x, y, bw, bh)):  # NaN passes every comparison
                raise DataError(f"{ann_path}: annotation {a.get('id')} of {file_name} has a non-finite bbox")
            if bw <= 0 or bh <= 0 or x < -tol or y < -tol or x + bw > w + tol or y + bh > h + tol:
                raise DataError(f"{ann_path}: box {[x, y, bw, bh]} of {file_name} is outside "
                                f"its {w}x{h} image")
            boxes.append([max(x, 0.0), max(y, 0.0), min(x + bw, w), min(y + bh, h)])
            labels.append(cat_index[cid])
            tracks.append(a.get("track_id"))
        fi = img.get("frame_index")
        if fi is not None and not _whole(fi):
            raise DataError(f"{ann_path}: image {file_name} has frame_index {reprlib.repr(fi)}, not a whole number")
        if not all(t is None or _whole(t) for t in tracks):
            raise DataError(f"{ann_path}: an annotation of {file_name} has a track_id that is not a whole number")
        has_tracks = bool(tracks) and all(t is not None for t in tracks)
        return {
            "id": img.get("id"), "file_name": file_name, "name": Path(file_name).stem,
            "width": w, "height": h, "scene": img.get("scene"), "split": img.get("split"),
            "drive": img.get("drive"), "frame_index": int(fi) if fi is not None else None,
            "time": img.get("time"),
            "boxes": np.asarray(boxes, np.float32).reshape(-1, 4),
            "labels": np.asarray(labels, np.int64),
            # drives carry track ids (-1 where a box has none); still images carry none
            "track_ids": np.asarray([-1 if t is None else int(t) for t in tracks], np.int64)
            if img.get("drive") is not None or has_tracks else None,
        }

    def load(self, i: int) -> Sample:
        r = self._records[i]
        rgb_path, x_path = self.root / "rgb" / r["file_name"], self.root / "x" / r["file_name"]
        rgb = _read_image(rgb_path, grey=False)
        x = _read_image(x_path, grey=True)
        if rgb.shape[:2] != x.shape[:2]:
            raise DataError(f"{x_path}: size {x.shape[1]}x{x.shape[0]} does not match rgb "
                            f"{rgb.shape[1]}x{rgb.shape[0]}")
        if rgb.shape[:2] != (r["height"], r["width"]):
            raise DataError(f"{rgb_path}: size {rgb.shape[1]}x{rgb.shape[0]} does not match "
                            f"annotations ({r['width']}x{r['height']})")
        return Sample(name=r["name"], rgb=rgb, x=x, boxes=r["boxes"].copy(),
                      labels=r["labels"].copy(), scene=r["scene"], labelled=True,
                      image_id=r["id"], drive=r["drive"], frame_index=r["frame_index"],
                      track_ids=None if r["track_ids"] is None else r["track_ids"].copy(),
                      time=r["time"])
