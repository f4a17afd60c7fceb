"""The frames log: one row per frame the agent saw, with its routing decision and outputs.

Images and feature tensors are blobs (by sha); the row holds only metadata and compact JSON
(detections, labels), so the log stays small enough to scan while driving.
"""
from __future__ import annotations

import functools
import json
import sqlite3
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from memory.errors import StoreError


def to_jsonable(obj: Any, decimals: int = 3) -> Any:
    """Numpy arrays and scalars to plain JSON values; floats rounded (compact detections)."""
    if isinstance(obj, np.ndarray):
        if np.issubdtype(obj.dtype, np.floating):
            return np.round(obj.astype(np.float64), decimals).tolist()
        return obj.tolist()
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item(), decimals)
    if isinstance(obj, float):
        return round(obj, decimals)
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v, decimals) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, decimals) for v in obj]
    return obj


def _rounded(obj: Any, decimals: int = 3) -> Any:
    """As ``to_jsonable`` but float arrays stay arrays (rounded), for orjson's numpy encoder;
    TypeError for anything but plain JSON values and numpy, so ``dumps`` hands it to json."""
    if type(obj) is float:  # the frame's scene probabilities: to_jsonable's answer without its type tests
        return round(obj, decimals)
    if isinstance(obj, np.ndarray):
        if obj.ndim == 0 or obj.dtype.kind not in "fiub":
            return to_jsonable(obj, decimals)
        if obj.dtype.kind == "f":
            return obj.astype(np.float64).round(decimals)  # np.round's own method, without its wrapper
        return np.ascontiguousarray(obj)
    if isinstance(obj, dict):
        return {str(k): _rounded(v, decimals) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_rounded(v, decimals) for v in obj]
    if obj is None or type(obj) in (str, int, float, bool) or isinstance(obj, np.generic):
        return to_jsonable(obj, decimals)
    raise TypeError(f"not a plain JSON value: {type(obj).__name__}")


def dumps(obj: Any) -> str | None:
    """Compact JSON, floats rounded to 1e-3: the same text as ``json.dumps(to_jsonable(obj),
    separators=(",", ":"))``, written by orjson (the agent logs up to 100 boxes a frame). What
    orjson would write otherwise goes through json: NaN and inf (orjson writes null), text
    outside printable ASCII (json escapes it), and types json refuses."""
    if obj is None:
        return None
    try:
        out = orjson.dumps(_rounded(obj), option=orjson.OPT_SERIALIZE_NUMPY)
    except TypeError:
        out = b"null"
    if b"null" in out or not out.isascii() or b"\x7f" in out:
        return json.dumps(to_jsonable(obj), separators=(",", ":"))
    return out.decode()


@dataclass
class Frame:
    """A logged frame. ``rgb``/``x`` are blob shas (``Store.get_image`` loads them)."""

    id: int
    drive: str | None
    frame_index: int | None
    time: float | None
    predicted_scene: str | None
    probs: dict | list | None
    novelty: float | None
    flagged: bool
    chosen_set: str | None
    rgb: str | None
    x: str | None
    width: int | None
    height: int | None
    detections: dict | None
    labels: dict | None  # ground truth carried by the stream
    true_scene: str | None
    created: float
    annotations: dict | None = None  # imported by ``import_labels``
    annotated: float | None = None
    features: dict[str, str] = field(default_factory=dict)  # name -> blob sha

    def boxes_labels(self, source: str = "labels") -> tuple[np.ndarray, np.ndarray] | None:
        """(boxes (N,4) float32 xyxy, labels (N,) int64) from ``labels`` or ``annotations``."""
        d = getattr(self, source)
        if d is None:
            return None
        boxes = np.asarray(d.get("boxes", []), np.float32).reshape(-1, 4)
        labels = np.asarray(d.get("labels", d.get("classes", [])), np.int64).reshape(-1)
        return boxes, labels


COLS = ("id, drive, frame_index, time, predicted_scene, probs, novelty, flagged, chosen_set, rgb, "
        "x, width, height, detections, labels, true_scene, created, annotations, annotated")


def _loads(s: str | None):
    return None if s is None else json.loads(s)


def row_to_frame(r, features: dict[str, str] | None = None) -> Frame:
    return Frame(r[0], r[1], r[2], r[3], r[4], _loads(r[5]), r[6], bool(r[7]), r[8], r[9], r[10],
                 r[11], r[12], _loads(r[13]), _loads(r[14]), r[15], r[16], _loads(r[17]), r[18],
                 features or {})


@functools.lru_cache(maxsize=16)
def _insert_sql(cols: tuple[str, ...]) -> str:
    return f"INSERT INTO frames({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})"


def insert(conn: sqlite3.Connection, values: dict) -> int:
    cur = conn.execute(_insert_sql(tuple(values)), list(values.values()))
    return int(cur.lastrowid)


def feature_map(conn: sqlite3.Connection, frame_ids: list[int]) -> dict[int, dict[str, str]]:
    out: dict[int, dict[str, str]] = {i: {} for i in frame_ids}
    for k in range(0, len(frame_ids), 500):
        chunk = frame_ids[k:k + 500]
        for fid, name, sha in conn.execute(
                f"SELECT frame_id, name, sha FROM features WHERE frame_id IN "
                f"({','.join('?' * len(chunk))})", chunk):
            out[fid][name] = sha
    return out


def get_many(conn: sqlite3.Connection, frame_ids: list[int]) -> list[Frame]:
    """Frames in the order asked; StoreError names the first id that does not exist."""
    ids = [int(i) for i in frame_ids]
    rows: dict[int, Any] = {}
    for k in range(0, len(ids), 500):
        chunk = ids[k:k + 500]
        for r in conn.execute(f"SELECT {COLS} FROM frames WHERE id IN "
                              f"({','.join('?' * len(chunk))})", chunk):
            rows[r[0]] = r
    missing = [i for i in ids if i not in rows]
    if missing:
        raise StoreError(f"frame {missing[0]}: no such frame")
    feats = feature_map(conn, ids)
    return [row_to_frame(rows[i], feats[i]) for i in ids]


def query(conn: sqlite3.Connection, drive: str | None = None, flagged: bool | None = None,
          since_id: int = 0, limit: int | None = None) -> list[Frame]:
    where, args = ["id > ?"], [int(since_id)]
    if drive is not None:
        where.append("drive = ?")
        args.append(drive)
    if flagged is not None:
        where.append("flagged = ?")
        args.append(int(flagged))
    sql = f"SELECT {COLS} FROM frames WHERE {' AND '.join(where)} ORDER BY id"
    if limit is not None:
        sql += f" LIMIT {int(limit)}"
    rows = conn.execute(sql, args).fetchall()
    feats = feature_map(conn, [r[0] for r in rows])
    return [row_to_frame(r, feats[r[0]]) for r in rows]
