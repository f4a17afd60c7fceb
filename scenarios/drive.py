"""Drives: seeded sequences of frames with ego motion and persistent, tracked objects, made of
segments whose scene changes (the stream the agent sees after deployment).

A spec is small JSON or YAML, e.g.::

    {"name": "day_to_fog", "seed": 7, "size": 256, "modality": "thermal", "fps": 10,
     "segments": [{"scene": "day", "frames": 60}, {"scene": "fog", "frames": 60, "density": 6}]}

The world (street, objects, their motion) comes from one generator seeded by (seed, name);
per-frame sensor noise from (seed, name, frame index). So the same spec always renders the same
frames, and frames can be streamed (``iter_drive``) or written (``render_drive``).
"""
from __future__ import annotations

import json
import re
import reprlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from scenarios.errors import DataError
from scenarios.sample import DEFAULT_CLASSES, Sample
from scenarios.scenes import get_scene
from scenarios.world import (CLASSES, DEFAULT_DENSITY, Street, Thing, _seed_of, check_classes,
                             check_modality, check_size, place, render_frame)

MAX_FRAMES = 100_000  # frames per drive (almost 3 hours at 10 fps): a typo must not start a week of rendering
NAME_RE = re.compile(r"[A-Za-z0-9_.-]{1,100}")  # fullmatch (a "$" lets a trailing newline through); 100: file names stay short
DESPAWN = (1.0, 100.0)  # objects leave when closer / farther than this (m, camera distance)
SPAWN_RATE = 0.5  # chance per frame to add an object while below the target count


@dataclass
class Segment:
    """A stretch of the drive under one scene."""

    scene: str
    frames: int
    density: float | None = None


@dataclass
class DriveSpec:
    """A drive: name (used in frame names), seed, image size, X modality, frame rate, ego speed
    (m/s), classes, and its segments."""

    name: str
    seed: int = 0
    size: int = 256
    modality: str = "thermal"
    fps: float = 10.0
    segments: list[Segment] = field(default_factory=list)
    ego_speed: float = 10.0
    classes: tuple[str, ...] = DEFAULT_CLASSES

    @property
    def frames(self) -> int:
        return sum(s.frames for s in self.segments)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["classes"] = list(self.classes)
        return d

    def validated(self) -> "DriveSpec":
        """This spec checked like a file (a spec built in code skips ``from_dict``)."""
        return DriveSpec.from_dict(self.to_dict(), f"drive {self.name!r}")

    @classmethod
    def from_dict(cls, d: dict, source: str = "drive spec") -> "DriveSpec":
        """Validate and build; every problem is one DataError line naming ``source``."""
        if not isinstance(d, dict):
            raise DataError(f"{source}: a drive spec must be a mapping, got {type(d).__name__}")
        known = {f for f in cls.__dataclass_fields__}
        extra = sorted(set(d) - known)
        if extra:
            raise DataError(f"{source}: unknown field {_short(extra[0])} (fields: {', '.join(sorted(known))})")
        try:
            name = d["name"]
        except KeyError:
            raise DataError(f"{source}: missing field 'name'") from None
        if not isinstance(name, str) or not NAME_RE.fullmatch(name):
            raise DataError(f"{source}: name must be 1..100 letters, digits, '_', '-' or '.', got {_short(name)}")

        def num(key, kind, default, lo, hi):
            v = d.get(key, default)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi or \
                    (kind is int and not float(v).is_integer()):  # range first: float() of a huge int overflows
                raise DataError(f"{source}: {key} must be a{'n integer' if kind is int else ' number'}"
                                f" in {lo}..{hi}, got {_short(v)}")
            return kind(v)

        seed = num("seed", int, 0, 0, 2**63 - 1)
        fps = num("fps", float, 10.0, 0.1, 1000.0)
        speed = num("ego_speed", float, 10.0, 0.0, 80.0)
        try:
            size = check_size(d.get("size", 256))
            modality = check_modality(d.get("modality", "thermal"))
            classes = check_classes(d.get("classes", DEFAULT_CLASSES))
        except DataError as e:
            raise DataError(f"{source}: {e}") from None
        segs = d.get("segments")
        if not isinstance(segs, list) or not segs:
            raise DataError(f"{source}: segments must be a non-empty list")
        segments = []
        for i, sg in enumerate(segs):
            where = f"{source}: segment {i}"
            if not isinstance(sg, dict) or "scene" not in sg or "frames" not in sg:
                raise DataError(f"{where} needs 'scene' and 'frames'")
            bad = sorted(set(sg) - {"scene", "frames", "density"})
            if bad:
                raise DataError(f"{where}: unknown field {_short(bad[0])}")
            try:
                get_scene(sg["scene"])
            except DataError as e:
                raise DataError(f"{where}: {e}") from None
            fr = sg["frames"]
            if isinstance(fr, bool) or not isinstance(fr, int) or not 1 <= fr <= MAX_FRAMES:
                raise DataError(f"{where}: frames must be an integer in 1..{MAX_FRAMES}, got {_short(fr)}")
            den = sg.get("density")
            if den is not None and (isinstance(den, bool) or not isinstance(den, (int, float))
                                    or not 0 <= den <= 100):
                raise DataError(f"{where}: density must be a number in 0..100, got {_short(den)}")
            segments.append(Segment(sg["scene"], fr, None if den is None else float(den)))
        total = sum(sg.frames for sg in segments)
        if total > MAX_FRAMES:
            raise DataError(f"{source}: {total} frames in all; a drive holds at most {MAX_FRAMES}")
        return cls(name, seed, size, modality, fps, segments, speed, classes)

    @classmethod
    def load(cls, path: str | Path) -> "DriveSpec":
        """Read a spec from JSON or YAML (by suffix; anything else tries JSON then YAML)."""
        path = Path(path)
        if not path.is_file():
            raise DataError(f"{path}: drive spec not found")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as e:
            raise DataError(f"{path}: a drive spec must be UTF-8 text ({e.reason} at byte {e.start})") from None
        try:
            if path.suffix.lower() in (".yaml", ".yml"):
                import yaml

                d = yaml.safe_load(text)
            else:
                d = json.loads(text)
        except Exception as e:  # json and yaml raise different types; both mean "malformed"
            raise DataError(f"{path}: malformed drive spec ({str(e).splitlines()[0]})") from None
        return cls.from_dict(d, str(path))


def _short(value) -> str:
    """A value for an error message, cut short (reprlib bounds depth and length before building
    the text: a YAML alias bomb must not become a megabyte of message)."""
    return reprlib.repr(value)


def _step(things: list[Thing], ego: float, dt: float) -> list[Thing]:
    """Move objects and drop the ones that left the view."""
    kept = []
    for t in things:
        t.x += t.vx * dt
        t.z += t.vz * dt
        z = t.z - ego
        if DESPAWN[0] < z < DESPAWN[1] and abs(t.x) < 14.0:
            kept.append(t)
    return kept


def iter_drive(spec: DriveSpec) -> Iterator[Sample]:
    """Render the drive frame by frame (no disk): frames carry drive, frame_index, time and
    track_ids; objects persist across frames and scene boundaries, new ones appear ahead."""
    spec = spec.validated()
    world = np.random.default_rng(_seed_of(spec.seed, "drive", spec.name))
    street = Street.random(world)
    ego = 0.0
    dt = 1.0 / spec.fps
    classes = tuple(spec.classes)
    first = spec.segments[0]
    dens0 = DEFAULT_DENSITY if first.density is None else first.density
    things = place(world, classes, int(round(dens0)), ego, [], 1, moving=True)
    next_id = 1 + len(things)
    fi = 0
    for seg in spec.segments:
        scene = get_scene(seg.scene)
        dens = DEFAULT_DENSITY if seg.density is None else seg.density
        for _ in range(seg.frames):
            rng = np.random.default_rng(_seed_of(spec.seed, spec.name, fi))
            name = f"{spec.name}_{fi:06d}"
            s = render_frame(scene, things, street, ego, rng, spec.size, spec.modality,
                             classes, name)
            s.drive, s.frame_index, s.time = spec.name, fi, round(fi * dt, 6)
            yield s
            fi += 1
            ego += spec.ego_speed * dt
            things = _step(things, ego, dt)
            labelled = sum(1 for t in things if t.cls is not None)
            if labelled < 1.5 * dens and world.random() < SPAWN_RATE:
                cls = classes[world.integers(len(classes))]
                zmax = CLASSES[cls].z_range[1]
                new = place(world, (cls,), 1, ego, things, next_id, moving=True,
                            z_range=(0.8 * zmax, zmax))
                things += new
                next_id += len(new)


def render_drive(spec: DriveSpec | str | Path, out: str | Path,
                 progress: Callable[[int, int, str], None] | None = None, force: bool = False,
                 keep: Callable[[Sample], None] | None = None) -> Path:
    """Write the drive as a paired-COCO dataset at ``out`` (atomically); ``spec`` may be a path."""
    from scenarios.paired import check_out_dir, write_paired

    spec = spec.validated() if isinstance(spec, DriveSpec) else DriveSpec.load(spec)
    check_out_dir(out, force)

    def gen():
        for s in iter_drive(spec):
            if keep is not None:
                keep(s)
            yield s

    info = {"generator": "scenarios.drive", "modality": spec.modality, "size": spec.size,
            "seed": spec.seed, "scenes": list(dict.fromkeys(s.scene for s in spec.segments)),
            "drive": spec.to_dict()}
    return write_paired(out, gen(), spec.classes, info, total=spec.frames, progress=progress,
                        force=force)


def drive_from_segments(name: str, segments: Sequence[tuple[str, int]], seed: int = 0,
                        size: int = 256, modality: str = "thermal", fps: float = 10.0) -> DriveSpec:
    """Convenience: a spec from (scene, frames) pairs, validated like a file."""
    return DriveSpec.from_dict({"name": name, "seed": seed, "size": size, "modality": modality,
                                "fps": fps,
                                "segments": [{"scene": s, "frames": n} for s, n in segments]},
                               f"drive {name!r}")
