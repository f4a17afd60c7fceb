"""Annotation round trip: a candidate's frames out as paired-COCO, labelled COCO json back in.

The export is the product's one on-disk pair layout (``ROOT/rgb/NAME.png``, ``ROOT/x/NAME.png``,
``ROOT/annotations.json``; category id = class index + 1), so any COCO labelling tool can work on
it. COCO image ``id`` is the store's frame id: that is what makes the way back safe. An import is
checked whole first (every image id a frame of that candidate, same file name and size, every box
valid, every category known) and then written in one transaction, so a file that does not match
changes nothing.
"""
from __future__ import annotations

import json
import math
import time as _time
from pathlib import Path
from typing import TYPE_CHECKING

from memory.blobs import write_atomic
from scenarios.files import atomic_folder
from memory.errors import StoreError
from memory.frames import Frame, dumps

if TYPE_CHECKING:
    from memory.store import Store

ANNOTATIONS = "annotations.json"


def file_name(f: Frame) -> str:
    """Unique (frame id first) and readable (drive, index) image name."""
    drive = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in (f.drive or "stream"))
    index = f.frame_index if f.frame_index is not None else 0
    return f"f{f.id:07d}_{drive}_{index:06d}.png"


def _class_names(store: "Store", frames: list[Frame], given: list[str] | None) -> list[str]:
    names = given or store.meta_get("class_names")
    if names:
        return list(names)
    top = -1
    for f in frames:
        for src in ("annotations", "labels"):
            bl = f.boxes_labels(src)
            if bl is not None and len(bl[1]):
                top = max(top, int(bl[1].max()))
    return [f"class{k}" for k in range(top + 1)]


def export_candidate(store: "Store", cand_id: int, out: str | Path,
                     class_names: list[str] | None = None) -> Path:
    """Write candidate ``cand_id``'s frames to ``out`` (absent or empty), atomically.

    Existing boxes are pre-filled: imported annotations if any, else the stream's ground truth.
    Categories: ``class_names``, else the store's ``class_names`` meta value, else ``classK``.
    """
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise StoreError(f"{out}: output exists and is not an empty directory")
    cand = store.candidates.get(cand_id)
    items = store.candidates.frames(cand_id, with_features=False)
    if not items:
        raise StoreError(f"candidate {cand_id}: holds no frames to export")
    frames = store.frames([it.frame_id for it in items])
    for f in frames:
        if f.rgb is None or f.x is None:
            raise StoreError(f"candidate {cand_id}: frame {f.id} was logged without images")
    names = _class_names(store, frames, class_names)
    scene = cand.info.get("scene") or f"candidate-{cand_id}"
    with atomic_folder(out) as tmp:  # out is absent or empty (checked above)
        (tmp / "rgb").mkdir()
        (tmp / "x").mkdir()
        images, anns = [], []
        for f in frames:
            name = file_name(f)
            (tmp / "rgb" / name).write_bytes(store.get_blob(f.rgb))  # PNG bytes as stored
            (tmp / "x" / name).write_bytes(store.get_blob(f.x))
            images.append({"id": f.id, "file_name": name, "width": f.width, "height": f.height,
                           "scene": scene, "drive": f.drive, "frame_index": f.frame_index,
                           "time": f.time, "predicted_scene": f.predicted_scene})
            bl = f.boxes_labels("annotations") or f.boxes_labels("labels")
            for box, lab in zip(*(bl or ((), ()))):
                x0, y0, x1, y1 = (float(v) for v in box)
                anns.append({"id": len(anns) + 1, "image_id": f.id, "category_id": int(lab) + 1,
                             "bbox": [round(x0, 2), round(y0, 2), round(x1 - x0, 2),
                                      round(y1 - y0, 2)],
                             "area": round((x1 - x0) * (y1 - y0), 2), "iscrowd": 0})
        coco = {"info": {"rgbx_candidate": cand_id, "store": str(store.root),
                         "exported": _time.time()},
                "images": images, "annotations": anns,
                "categories": [{"id": k + 1, "name": n} for k, n in enumerate(names)]}
        write_atomic(tmp / ANNOTATIONS, json.dumps(coco, indent=1).encode(), fsync=False)
    return out


def _bad(path: Path, msg: str) -> StoreError:
    return StoreError(f"{path}: {msg}; nothing imported")


def parse_labels(store: "Store", cand_id: int, path: Path) -> dict[int, dict]:
    """Validate a labelled COCO file against the candidate; {frame_id: {"boxes", "labels"}}."""
    if not path.is_file():
        raise StoreError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    try:
        coco = json.loads(path.read_text())
    except FileNotFoundError:
        raise StoreError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise _bad(path, f"not valid JSON ({e})") from None
    if not isinstance(coco, dict) or not isinstance(coco.get("images"), list):
        raise _bad(path, "not a COCO file (no images list)")
    frames = {f.id: f for f in store.frames(
        [it.frame_id for it in store.candidates.frames(cand_id, with_features=False)])}
    known = store.meta_get("class_names")
    cats = {}
    for c in coco.get("categories") or []:
        if not isinstance(c, dict) or not isinstance(c.get("id"), int) or c["id"] < 1:
            raise _bad(path, f"bad category {c!r} (ids are class index + 1)")
        if known and (c["id"] > len(known) or known[c["id"] - 1] != c.get("name")):
            raise _bad(path, f"category {c['id']} {c.get('name')!r} does not match the store's "
                             f"classes {known}")
        cats[c["id"]] = c.get("name")
    out: dict[int, dict] = {}
    for img in coco["images"]:
        fid = img.get("id") if isinstance(img, dict) else None
        if not isinstance(fid, int) or fid not in frames:
            raise _bad(path, f"image id {fid!r} is not a frame of candidate {cand_id}")
        if fid in out:
            raise _bad(path, f"image id {fid} appears twice")
        f = frames[fid]
        if img.get("file_name") != file_name(f):
            raise _bad(path, f"image {fid} file_name {img.get('file_name')!r} != "
                             f"{file_name(f)!r}")
        if (img.get("width"), img.get("height")) != (f.width, f.height):
            raise _bad(path, f"image {fid} size {img.get('width')}x{img.get('height')} != "
                             f"{f.width}x{f.height}")
        out[fid] = {"boxes": [], "labels": []}
    for a in coco.get("annotations") or []:
        iid = a.get("image_id") if isinstance(a, dict) else None
        if iid not in out:
            raise _bad(path, f"annotation {a.get('id') if isinstance(a, dict) else a!r} "
                             f"refers to image {iid!r}, not in images")
        if a.get("category_id") not in cats:
            raise _bad(path, f"annotation {a.get('id')} has unknown category "
                             f"{a.get('category_id')!r}")
        bb = a.get("bbox")
        if (not isinstance(bb, list) or len(bb) != 4
                or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in bb)
                or bb[2] <= 0 or bb[3] <= 0):
            raise _bad(path, f"annotation {a.get('id')} has bad bbox {bb!r} (x, y, w, h; w, h > 0)")
        x, y, w, h = (float(v) for v in bb)
        f, tol = frames[iid], 0.5  # rounding of stored coordinates, as the dataset reader allows
        if x < -tol or y < -tol or x + w > f.width + tol or y + h > f.height + tol:
            raise _bad(path, f"annotation {a.get('id')} box {bb!r} is outside its {f.width}x{f.height} frame")
        out[iid]["boxes"].append([max(x, 0.0), max(y, 0.0), min(x + w, f.width), min(y + h, f.height)])
        out[iid]["labels"].append(int(a["category_id"]) - 1)
    if not out:
        raise _bad(path, "holds no images")
    return out


def import_labels(store: "Store", cand_id: int, coco_json: str | Path) -> int:
    """Store the file's boxes as the ``annotations`` of its frames; returns images updated."""
    path = Path(coco_json)
    labels = parse_labels(store, cand_id, path)
    now = _time.time()
    with store._write("import labels") as c:
        for fid, d in labels.items():
            c.execute("UPDATE frames SET annotations = ?, annotated = ? WHERE id = ?",
                      [dumps(d), now, fid])
    return len(labels)
