"""Procedural road-scene renderer: co-registered RGB and X (thermal or gated) frames with exact boxes.

One code path for every scene (parameters come from ``scenarios.scenes``). The world is built as
per-pixel *layers* (depth, albedo, near-infrared reflectance, temperature, emission); each
modality is a function of the layers and the scene: RGB = albedo x (ambient + headlights) +
lamps, then Koschmieder fog, particles, glare, gain and noise; thermal = temperature (from a small
heat model of surface roles) with weak fog, blur, noise and automatic gain; gated = NIR
reflectance x range gate x two-way attenuation. Objects are drawn once, as part ids into an id
map, and looked up into every layer, so boxes are identical in both modalities by construction.
"""
from __future__ import annotations

import reprlib
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np

from scenarios.errors import DataError
from scenarios.sample import DEFAULT_CLASSES, Sample
from scenarios.scenes import Scene, get_scene, scene_names

# Bump whenever a change here or in scenarios/scenes.py changes rendered pixels: the shipped
# stacks (adapt/stacks/) record it and are refused as stale when it moves.
RENDER_VERSION = 1
CAM_HEIGHT = 1.5  # metres
FOCAL = 1.3  # focal length in image widths (about 42 degrees horizontal field of view)
HORIZON = 0.42  # horizon row as a fraction of image height
ROAD_HALF = 5.25  # road half width (two lanes each way of 3.5 m, ego in the middle lane)
SIDEWALK = 8.0  # sidewalk outer edge
FACADE = 12.0  # building line
SEG_LEN = 9.0  # length of one building along the road
POLE_EVERY = 27.0  # street light spacing
LAMP_ARM, LAMP_HEIGHT = 1.2, 6.1  # street-lamp head: reach over the road and height (m)
LAMP_POOL = 0.4  # illuminance right under a street lamp at the scene's full ``lamp`` (0..1 of daylight)
LAMP_COLOUR = (1.0, 0.85, 0.55)  # sodium-ish street-lamp colour: the lamp head and the light it casts
LAMP_RGB = np.array(LAMP_COLOUR, np.float32)
PARTS_PER_OBJECT = 16  # part ids per object in the id map
DEFAULT_DENSITY = 8.0  # mean objects placed per still frame (some are then dropped)
MIN_VISIBLE = 0.35  # drop an object when less of it than this is visible (occlusion)
MIN_IN_FRAME = 0.5  # ... or when less than this of its box lies inside the image


# ----------------------------------------------------------------------------- surface roles


@dataclass(frozen=True)
class Role:
    """How a kind of surface heats up and reflects: temperature = air + solar load + coupling
    to an internal heat source, blended with the reflected sky (low-emissivity surfaces)."""

    absorb: float  # fraction of solar load absorbed
    core: float | None = None  # internal heat source temperature (body 36, engine 80)
    coupling: float = 0.0  # how strongly the surface follows the core
    sky_reflect: float = 0.0  # reflected sky fraction (glass, bare metal)
    nir: float | None = None  # near-infrared reflectance (None: from the visible albedo)
    lamp: bool = False  # emits light (scaled by the scene's ``lamp``)


SOLAR_LOAD = 20.0  # degrees C above air of a black surface at solar = 1

ROLES: dict[str, Role] = {
    "skin": Role(absorb=0.1, core=36.0, coupling=0.6, nir=0.5),
    "clothes": Role(absorb=0.45, core=36.0, coupling=0.38),
    "car_body": Role(absorb=0.55, core=70.0, coupling=0.1),
    "engine": Role(absorb=0.5, core=80.0, coupling=0.33),
    "tyre": Role(absorb=0.9, core=45.0, coupling=0.25, nir=0.05),
    "glass": Role(absorb=0.2, core=25.0, coupling=0.15, sky_reflect=0.6, nir=0.08),
    "metal": Role(absorb=0.5, sky_reflect=0.45),
    "plastic": Role(absorb=0.6),
    "lamp": Role(absorb=0.2, core=60.0, coupling=0.3, nir=0.6, lamp=True),
    "road": Role(absorb=0.85, nir=0.18),
    "paint": Role(absorb=0.45, nir=0.7),
    "sidewalk": Role(absorb=0.65, nir=0.35),
    "grass": Role(absorb=0.3, nir=0.6),
    "facade": Role(absorb=0.5, core=20.0, coupling=0.25, nir=0.35),
    "window": Role(absorb=0.2, core=22.0, coupling=0.3, sky_reflect=0.5, nir=0.1),
}


def role_temperature(role: Role, scene: Scene, heated: bool = True) -> float:
    """Surface temperature (degrees C) of ``role`` under ``scene``; wet surfaces follow the air.
    ``heated=False``: the internal source is off (a parked car's engine has cooled down)."""
    solar = scene.solar * (1.0 - 0.7 * scene.wet)
    t = scene.t_air + solar * role.absorb * SOLAR_LOAD
    if heated and role.core is not None:
        t += role.coupling * (role.core - t)
    return (1.0 - role.sky_reflect) * t + role.sky_reflect * scene.t_sky


# ----------------------------------------------------------------------------- camera geometry


@dataclass(frozen=True)
class Geometry:
    """Scene-independent per-pixel geometry of the camera for one image size (cached), plus
    fixed texture and noise tiles that frames crop at random offsets (cheaper than drawing
    fresh noise every frame, and still seeded)."""

    size: int
    f: float
    cx: float
    yh: float
    zrow: np.ndarray  # (H,) ground distance of each row (inf above the horizon)
    ground: np.ndarray  # (H, W) bool: below the horizon
    ground_f: np.ndarray  # (H, W) float32 version of ``ground``
    depth: np.ndarray  # (H, W) ground distance, 1e6 above the horizon
    dash_z: np.ndarray  # (H,) ground distance of each row, 0 above the horizon
    regions: np.ndarray  # (H, W) uint8 static region label (sky, road, sidewalk, grass)
    lane: np.ndarray  # (H, W) bool: dashed lane-line positions (before dashing)
    edge: np.ndarray  # (H, W) bool: solid road-edge lines
    zcol: np.ndarray  # (W,) distance at which a column meets the building line
    ybot: np.ndarray  # (W,) row where the building line meets the ground
    side: np.ndarray  # (W,) 0 = left building line, 1 = right
    beam: np.ndarray  # (W,) headlight lateral profile
    win_rows: np.ndarray  # (H, W) bool: window rows on the building line
    win_hash: np.ndarray  # (H, W) per-floor hash in [0, 1)
    rows: np.ndarray  # (H, 1) row centres
    sky: np.ndarray  # (H, 1) 0 at horizon .. 1 at top
    tex_hf: np.ndarray  # (2H, 2W) fine texture, unit variance
    tex_lf: np.ndarray  # (2H, 2W) coarse patches, unit variance
    noise: np.ndarray  # (2H, 2W, 3) unit normal noise


# region labels of the background (row index into the per-scene region tables)
SKY, ROAD, WALK, GRASS, PAINT, FACADE, WINDOW, LIT = range(8)
REGION_ROLES = ("road", "road", "sidewalk", "grass", "paint", "facade", "window", "window")
REGION_RGB = np.array([(0, 0, 0), (0.22, 0.22, 0.23), (0.42, 0.4, 0.38), (0.2, 0.32, 0.12),
                       (0.8, 0.8, 0.78), (0, 0, 0), (0.12, 0.12, 0.13), (0.12, 0.12, 0.13)],
                      np.float32)
SNOW_RGB = np.array([0.86, 0.88, 0.9], np.float32)
GROUND_REGIONS = (ROAD, WALK, GRASS, PAINT)  # these take snow and wetness


@lru_cache(maxsize=8)
def geometry(size: int) -> Geometry:
    h = w = size
    f = FOCAL * w
    cx, yh = w / 2.0, HORIZON * h
    ys = np.arange(h, dtype=np.float64) + 0.5
    us = np.arange(w, dtype=np.float64) + 0.5
    below = ys > yh + 0.5
    zrow = np.where(below, f * CAM_HEIGHT / np.maximum(ys - yh, 1e-6), np.inf)
    z0 = np.where(below, zrow, 0.0)
    xg = (us[None, :] - cx) / f * z0[:, None]
    ax = np.abs(xg)
    ground = np.broadcast_to(below[:, None], (h, w)).copy()
    regions = np.full((h, w), SKY, np.uint8)
    regions[ground] = GRASS
    regions[ground & (ax < SIDEWALK)] = WALK
    regions[ground & (ax < ROAD_HALF)] = ROAD
    lane = ground & (np.abs(ax - 1.75) < 0.09)
    edge = ground & (np.abs(ax - (ROAD_HALF - 0.2)) < 0.09)
    du = np.maximum(np.abs(us - cx), 0.5)
    zcol = FACADE * f / du
    ybot = yh + f * CAM_HEIGHT / zcol
    beam = np.exp(-(((us - cx) / f) / 0.3) ** 2)
    hrow = CAM_HEIGHT + (yh - ys[:, None]) * zcol[None, :] / f
    win_rows = ((hrow % 3.2) > 1.2) & ((hrow % 3.2) < 2.6) & (hrow > 2.0)
    hsh = np.sin(np.floor(hrow / 3.2) * 78.233) * 43758.5453
    sky = np.clip((yh - ys) / max(yh, 1), 0, 1)[:, None]
    rng = np.random.default_rng(12345 + size)
    hf = cv2.GaussianBlur(rng.standard_normal((2 * h, 2 * w)).astype(np.float32), (0, 0), 0.7)
    lf = cv2.GaussianBlur(rng.standard_normal((2 * h, 2 * w)).astype(np.float32), (0, 0),
                          max(2.0, size / 24))
    noise = rng.standard_normal((2 * h, 2 * w, 3)).astype(np.float32)
    f32 = np.float32
    return Geometry(size, f, cx, yh, zrow.astype(f32), ground, ground.astype(f32),
                    np.where(below[:, None], z0[:, None], 1e6).astype(f32) * np.ones((1, w), f32),
                    z0.astype(f32), regions, lane, edge, zcol.astype(f32), ybot.astype(f32),
                    (us >= cx).astype(np.int64), beam.astype(f32), win_rows,
                    (hsh - np.floor(hsh)).astype(f32), ys.astype(f32)[:, None], sky.astype(f32),
                    hf / hf.std(), lf / lf.std(), noise)


def noise_like(geo: Geometry, rng: np.random.Generator, channels: int = 0) -> np.ndarray:
    """Unit-normal noise for one frame: a random crop (and sign) of the fixed noise tile."""
    h = geo.size
    oy, ox, c = rng.integers(0, h), rng.integers(0, h), rng.integers(0, 3)
    tile = geo.noise[oy:oy + h, ox:ox + h]
    n = tile if channels else tile[:, :, c]
    return -n if rng.random() < 0.5 else n


# ----------------------------------------------------------------------------- object classes


@dataclass
class Part:
    """One coloured piece of an object: a role, an RGB albedo and primitives in metres
    (x lateral from the object's centre, y up from the ground)."""

    role: str
    rgb: tuple[float, float, float]
    prims: list  # ("poly", [(x, y), ...]) | ("circle", (x, y), r, thick_m) | ("line", p0, p1, thick_m)
    nir: float | None = None


def _colour(rng, lo=0.05, hi=0.9) -> tuple[float, float, float]:
    return tuple(float(v) for v in rng.uniform(lo, hi, 3))


def _person(rng) -> list[Part]:
    h = rng.uniform(1.5, 1.9)
    stride = rng.uniform(-0.12, 0.12) * h
    shirt, pants = _colour(rng), _colour(rng, 0.03, 0.6)
    skin = tuple(float(v) for v in np.array([0.85, 0.62, 0.5]) * rng.uniform(0.45, 1.05))
    hip, sh = 0.48 * h, 0.81 * h
    legs = [("poly", [(-0.1 * h, hip), (0.0, hip), (-0.02 * h + stride / 2, 0), (-0.09 * h + stride / 2, 0)]),
            ("poly", [(0.0, hip), (0.1 * h, hip), (0.09 * h - stride / 2, 0), (0.02 * h - stride / 2, 0)])]
    torso = [("poly", [(-0.11 * h, hip), (0.11 * h, hip), (0.14 * h, sh), (-0.14 * h, sh)]),
             ("poly", [(-0.14 * h, sh), (-0.11 * h, sh), (-0.13 * h, 0.5 * h), (-0.17 * h, 0.52 * h)]),
             ("poly", [(0.11 * h, sh), (0.14 * h, sh), (0.17 * h, 0.52 * h), (0.13 * h, 0.5 * h)])]
    head = [("circle", (0.0, 0.9 * h), 0.068 * h, 0.0),
            ("poly", [(-0.03 * h, sh), (0.03 * h, sh), (0.03 * h, 0.85 * h), (-0.03 * h, 0.85 * h)])]
    return [Part("clothes", pants, legs), Part("clothes", shirt, torso), Part("skin", skin, head)]


def _car_end(rng, front: bool) -> list[Part]:
    """A car seen from behind (tail lights) or from the front (headlights, warm grille)."""
    w, h = rng.uniform(1.7, 1.95), rng.uniform(1.35, 1.65)
    body = _colour(rng, 0.05, 0.95)
    belt = 0.55 * h
    parts = [
        Part("tyre", (0.04, 0.04, 0.04), [("poly", [(-0.47 * w, 0), (-0.3 * w, 0), (-0.3 * w, 0.3 * h), (-0.47 * w, 0.3 * h)]),
                                           ("poly", [(0.3 * w, 0), (0.47 * w, 0), (0.47 * w, 0.3 * h), (0.3 * w, 0.3 * h)])]),
        Part("car_body", body, [("poly", [(-0.5 * w, 0.14 * h), (0.5 * w, 0.14 * h), (0.5 * w, belt), (-0.5 * w, belt)]),
                                ("poly", [(-0.46 * w, belt), (0.46 * w, belt), (0.36 * w, h), (-0.36 * w, h)])]),
        Part("glass", (0.12, 0.14, 0.18), [("poly", [(-0.4 * w, belt + 0.05 * h), (0.4 * w, belt + 0.05 * h),
                                                     (0.32 * w, 0.94 * h), (-0.32 * w, 0.94 * h)])]),
    ]
    lamp_rgb = (1.0, 0.95, 0.8) if front else (0.95, 0.08, 0.05)
    lamps = [("poly", [(-0.47 * w, 0.38 * h), (-0.33 * w, 0.38 * h), (-0.33 * w, 0.47 * h), (-0.47 * w, 0.47 * h)]),
             ("poly", [(0.33 * w, 0.38 * h), (0.47 * w, 0.38 * h), (0.47 * w, 0.47 * h), (0.33 * w, 0.47 * h)])]
    parts.append(Part("lamp", lamp_rgb, lamps))
    warm = ([("poly", [(-0.25 * w, 0.22 * h), (0.25 * w, 0.22 * h), (0.25 * w, 0.4 * h), (-0.25 * w, 0.4 * h)])] if front
            else [("poly", [(0.2 * w, 0.14 * h), (0.3 * w, 0.14 * h), (0.3 * w, 0.2 * h), (0.2 * w, 0.2 * h)])])
    parts.append(Part("engine", (0.08, 0.08, 0.09), warm))
    return parts


def _car_side(rng) -> list[Part]:
    length, h = rng.uniform(3.8, 4.6), rng.uniform(1.35, 1.6)
    body = _colour(rng, 0.05, 0.95)
    m = 1.0 if rng.random() < 0.5 else -1.0  # facing right or left
    L = length / 2
    r = 0.2 * h + 0.03
    belt = 0.55 * h

    def X(v):  # mirror lateral coordinates
        return m * v

    lower = [(X(-L), 0.18 * h), (X(L * 0.96), 0.18 * h), (X(L), 0.32 * h), (X(L * 0.95), belt), (X(-L), belt)]
    cabin = [(X(-0.72 * L), belt), (X(0.45 * L), belt), (X(0.12 * L), h), (X(-0.55 * L), h)]
    win = [(X(-0.64 * L), belt + 0.05 * h), (X(0.36 * L), belt + 0.05 * h), (X(0.1 * L), 0.93 * h), (X(-0.5 * L), 0.93 * h)]
    return [
        Part("car_body", body, [("poly", lower), ("poly", cabin)]),
        Part("glass", (0.12, 0.14, 0.18), [("poly", win)]),
        Part("engine", tuple(c * 0.9 for c in body),
             [("poly", [(X(0.55 * L), 0.3 * h), (X(0.95 * L), 0.3 * h), (X(0.92 * L), belt), (X(0.55 * L), belt)])]),
        Part("tyre", (0.04, 0.04, 0.04), [("circle", (X(-0.62 * L), r), r, 0.0), ("circle", (X(0.62 * L), r), r, 0.0)]),
        Part("metal", (0.6, 0.6, 0.62), [("circle", (X(-0.62 * L), r), 0.45 * r, 0.0), ("circle", (X(0.62 * L), r), 0.45 * r, 0.0)]),
        Part("lamp", (0.95, 0.1, 0.05), [("poly", [(X(-L), 0.4 * h), (X(-0.94 * L), 0.4 * h), (X(-0.94 * L), 0.5 * h), (X(-L), 0.5 * h)])]),
    ]


def _car(rng) -> list[Part]:
    k = rng.random()
    return _car_side(rng) if k < 0.3 else _car_end(rng, front=k < 0.5)


def _bicycle(rng) -> list[Part]:
    r = rng.uniform(0.32, 0.36)
    base = rng.uniform(1.0, 1.1)
    m = 1.0 if rng.random() < 0.5 else -1.0
    frame = _colour(rng, 0.1, 1.0)
    tube = 0.045
    rear, front = (m * -base / 2, r), (m * base / 2, r)
    bb = (m * -0.05, r - 0.02)
    seat = (m * -base / 2 + m * 0.28, r + 0.55)
    head = (m * base / 2 - m * 0.12, r + 0.5)
    bar = (m * base / 2 - m * 0.16, r + 0.68)
    wheel_t = 0.07
    return [
        Part("tyre", (0.05, 0.05, 0.05), [("circle", rear, r, wheel_t), ("circle", front, r, wheel_t)]),
        Part("metal", frame, [("line", rear, seat, tube), ("line", rear, bb, tube), ("line", bb, seat, tube),
                              ("line", bb, head, tube), ("line", seat, head, tube), ("line", head, front, tube),
                              ("line", head, bar, tube)], nir=0.5),
        Part("plastic", (0.05, 0.05, 0.05), [("poly", [(seat[0] - 0.12, seat[1]), (seat[0] + 0.12, seat[1]),
                                                     (seat[0] + 0.12, seat[1] + 0.06), (seat[0] - 0.12, seat[1] + 0.06)]),
                                            ("line", (bar[0] - 0.15, bar[1]), (bar[0] + 0.15, bar[1]), 0.05)]),
    ]


@dataclass(frozen=True)
class ObjectClass:
    """Where a class stands and how fast it moves (as data), and how to build its parts."""

    name: str
    build: Callable[[np.random.Generator], list[Part]]
    lanes: tuple[tuple[float, float], ...]  # (lateral centre, jitter) choices
    z_range: tuple[float, float]  # camera distance range of a still frame
    speed: tuple[float, float]  # along-road speed range (m/s), sign from the lane side
    footprint: float  # along-road extent for collision-free placement (m)
    half_width: float  # lateral half extent (m)
    parks_off_road: bool = False  # standing still when placed beside the road
    crosses_road: bool = False  # moves across the road when placed on it
    keeps_right: bool = False  # direction set by the lane side (traffic), else either way


CLASSES: dict[str, ObjectClass] = {
    c.name: c
    for c in (
        ObjectClass("person", _person, ((6.2, 1.2), (-6.2, 1.2), (0.0, 4.5), (0.0, 4.5)), (4.0, 22.0),
                    (0.8, 1.6), 0.8, 0.35, crosses_road=True),
        ObjectClass("car", _car, ((0.0, 0.3), (3.5, 0.3), (-3.5, 0.3), (6.2, 0.2), (-6.2, 0.2)),
                    (5.0, 30.0), (5.0, 12.0), 5.0, 1.0, parks_off_road=True, keeps_right=True),
        ObjectClass("bicycle", _bicycle, ((5.9, 0.6), (-5.9, 0.6), (4.6, 0.3), (-4.6, 0.3),
                                          (0.0, 3.0), (0.0, 3.0)),
                    (4.0, 17.0), (2.5, 5.0), 2.0, 0.9),
    )
}


def check_classes(classes: Sequence[str]) -> tuple[str, ...]:
    if not isinstance(classes, (list, tuple)) or not all(isinstance(c, str) for c in classes):
        raise DataError(f"classes must be a list of class names, got {reprlib.repr(classes)}")
    classes = tuple(classes)
    bad = [c for c in classes if c not in CLASSES]
    if bad or not classes:
        raise DataError(f"unknown class {str(bad[0])[:40] if bad else ''!r} (known: {', '.join(CLASSES)})")
    twice = sorted({c for c in classes if classes.count(c) > 1})
    if twice:  # a class listed twice would get two category ids for one kind of object
        raise DataError(f"class {reprlib.repr(twice[0])} is listed twice")
    return classes


# ----------------------------------------------------------------------------- world state


@dataclass
class Thing:
    """An object in the world: class (None for unlabelled street furniture), lateral position,
    along-road position (world), velocity, and parts fixed at spawn so its look persists."""

    track_id: int
    cls: str | None
    x: float
    z: float
    vx: float
    vz: float
    parts: list[Part]
    t_jitter: float = 0.0
    parked: bool = False  # a car standing beside the road: engine off and cold (see spawn)


@dataclass
class Street:
    """Buildings and street lights along the road, keyed to the along-road position so they
    persist while the ego car drives."""

    heights: np.ndarray  # (n, 2) building height per segment and side (0 = gap)
    colours: np.ndarray  # (n, 2, 3)
    lit: float  # fraction of lit windows at night
    pole_phase: float

    @staticmethod
    def random(rng: np.random.Generator, n: int = 64) -> "Street":
        h = rng.uniform(4.0, 22.0, (n, 2)) * (rng.random((n, 2)) > 0.2)
        grey = rng.uniform(0.25, 0.7, (n, 2, 1))
        tint = rng.uniform(0.85, 1.15, (n, 2, 3))
        return Street(h.astype(np.float32), (grey * tint).astype(np.float32),
                      float(rng.uniform(0.15, 0.5)), float(rng.uniform(0, POLE_EVERY)))


def spawn(rng: np.random.Generator, cls: str, track_id: int, z_range: tuple[float, float],
          ego: float, moving: bool) -> Thing:
    """A new object of class ``cls`` at a camera distance drawn from ``z_range``."""
    oc = CLASSES[cls]
    lane, jit = oc.lanes[rng.integers(len(oc.lanes))]
    x = lane + rng.uniform(-jit, jit)
    z = ego + rng.uniform(*z_range)
    vx = vz = 0.0
    on_road = abs(lane) < ROAD_HALF
    # Cars beside the road are parked, their engines cold: thermal loses them where the
    # background is near air temperature (fog, night) while RGB still sees them up close or
    # under a street lamp -- objects that only one modality carries, inside one scene.
    parked = oc.parks_off_road and not on_road
    if moving:
        speed = rng.uniform(*oc.speed)
        if oc.crosses_road and on_road:
            vx = speed * (1 if rng.random() < 0.5 else -1)
        elif not parked:
            direction = (-1.0 if lane < 0 else 1.0) if oc.keeps_right else rng.choice([-1.0, 1.0])
            vz = speed * direction
    return Thing(track_id, cls, float(x), float(z), float(vx), float(vz), oc.build(rng),
                 float(rng.normal(0, 1.2)), parked)


def _collides(t: Thing, others: Iterable[Thing]) -> bool:
    oc = CLASSES[t.cls]
    for o in others:
        if o.cls is None:
            continue
        oo = CLASSES[o.cls]
        if abs(t.x - o.x) < oc.half_width + oo.half_width and \
                abs(t.z - o.z) < (oc.footprint + oo.footprint) / 2:
            return True
    return False


def place(rng: np.random.Generator, classes: Sequence[str], n: int, ego: float,
          existing: list[Thing], next_id: int, moving: bool,
          z_range: tuple[float, float] | None = None) -> list[Thing]:
    """Place up to ``n`` objects (random classes) without overlapping ``existing`` ones."""
    out: list[Thing] = []
    for _ in range(n):
        for _try in range(8):
            cls = classes[rng.integers(len(classes))]
            t = spawn(rng, cls, next_id, z_range or CLASSES[cls].z_range, ego, moving)
            if not _collides(t, existing + out):
                out.append(t)
                next_id += 1
                break
    return out


def poles(street: Street, ego: float, far: float = 80.0) -> list[Thing]:
    """Street lights in view (unlabelled distractors: thin, tall, lit at night)."""
    first = np.ceil((ego + 2.0 - street.pole_phase) / POLE_EVERY)
    out = []
    for k in range(int(first), int(first + far / POLE_EVERY) + 1):
        z = street.pole_phase + k * POLE_EVERY
        for side in (-1, 1):
            x = side * (ROAD_HALF + 0.6)
            arm = -side * LAMP_ARM
            parts = [Part("metal", (0.35, 0.36, 0.38), [("poly", [(-0.08, 0), (0.08, 0), (0.06, 6.0), (-0.06, 6.0)]),
                                                         ("line", (0, 6.0), (arm, 6.2), 0.08)], nir=0.35),
                     Part("lamp", LAMP_COLOUR, [("poly", [(arm - 0.25, 6.1), (arm + 0.25, 6.1), (arm + 0.25, 6.25), (arm - 0.25, 6.25)])])]
            out.append(Thing(-1, None, x, z, 0.0, 0.0, parts))
    return out


# ----------------------------------------------------------------------------- rasterising


@dataclass
class Layers:
    depth: np.ndarray
    albedo: np.ndarray
    nir: np.ndarray
    temp: np.ndarray
    emit: np.ndarray
    sky: np.ndarray  # bool mask
    ids: np.ndarray  # uint16 part-id map (0 = background)
    shade: np.ndarray  # uint8 contact-shadow mask on the ground (1 = in an object's shadow)
    pool: np.ndarray | None = None  # (H, W) street-lamp illuminance, 1 right under a lamp


SHIFT = 4  # sub-pixel bits for cv2 drawing


def _raster(ids: np.ndarray, parts: list[Part], base: int, u0: float, yg: float, s: float) -> None:
    k = 1 << SHIFT
    for j, part in enumerate(parts):
        pid = (base + j,)
        for prim in part.prims:
            if prim[0] == "poly":
                pts = np.array([[(u0 + x * s) * k, (yg - y * s) * k] for x, y in prim[1]], np.int32)
                cv2.fillPoly(ids, [pts], pid, cv2.LINE_8, SHIFT)
            elif prim[0] == "circle":
                (x, y), r, th = prim[1], prim[2], prim[3]
                c = (int((u0 + x * s) * k), int((yg - y * s) * k))
                thick = -1 if th <= 0 else max(1, int(round(th * s)))
                cv2.circle(ids, c, max(1, int(r * s * k)), pid, thick, cv2.LINE_8, SHIFT)
            else:  # line
                (x0, y0), (x1, y1), th = prim[1], prim[2], prim[3]
                cv2.line(ids, (int((u0 + x0 * s) * k), int((yg - y0 * s) * k)),
                         (int((u0 + x1 * s) * k), int((yg - y1 * s) * k)), pid,
                         max(1, int(round(th * s))), cv2.LINE_8, SHIFT)


def _extent(parts: list[Part]) -> tuple[float, float, float, float]:
    """Object extent in metres (x0, x1, y0, y1) from its primitives."""
    xs, ys = [], []
    for part in parts:
        for prim in part.prims:
            if prim[0] == "poly":
                xs += [p[0] for p in prim[1]]
                ys += [p[1] for p in prim[1]]
            elif prim[0] == "circle":
                (x, y), r = prim[1], prim[2]
                xs += [x - r, x + r]
                ys += [y - r, y + r]
            else:
                xs += [prim[1][0], prim[2][0]]
                ys += [prim[1][1], prim[2][1]]
    return min(xs), max(xs), min(ys), max(ys)


def _region_tables(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-region albedo, NIR reflectance and temperature under ``scene`` (snow, wetness)."""
    snow = scene.ground_snow
    rgb = REGION_RGB.copy()
    nir = np.array([0.0] + [ROLES[r].nir for r in REGION_ROLES[1:]], np.float32)
    temp = np.array([scene.t_sky] + [role_temperature(ROLES[r], scene) for r in REGION_ROLES[1:]],
                    np.float32)
    g = list(GROUND_REGIONS)
    rgb[[ROAD, WALK]] *= 1.0 - 0.35 * scene.wet
    rgb[g] = (1 - snow) * rgb[g] + snow * SNOW_RGB
    nir[g] = (1 - snow) * nir[g] + snow * 0.8
    temp[g] = (1 - snow) * temp[g] + snow * min(scene.t_air - 1.0, 0.0)
    return rgb, nir, temp


def _background(geo: Geometry, scene: Scene, street: Street, ego: float,
                rng: np.random.Generator) -> Layers:
    """Ground, lane marks, buildings with windows and sky as per-pixel layers."""
    h = w = geo.size
    f32 = np.float32
    lab = geo.regions.copy()
    dash = (((geo.dash_z + ego) % 9.0) < 3.5)[:, None]
    lab[geo.edge | (geo.lane & dash)] = PAINT
    # buildings: one height per segment and side, keyed to the along-road position
    zw = geo.zcol + ego
    seg = np.floor(zw / SEG_LEN).astype(np.int64) % len(street.heights)
    hb = street.heights[seg, geo.side]
    ytop = geo.yh - geo.f * (hb - CAM_HEIGHT) / geo.zcol
    facade = (geo.rows >= ytop[None, :]) & (geo.rows < geo.ybot[None, :]) & (hb[None, :] > 0)
    lab[facade] = FACADE
    win_col = ((zw % 3.0) > 1.0) & ((zw % 3.0) < 2.3)
    win = facade & geo.win_rows & win_col[None, :]
    lab[win] = WINDOW
    col_hash = (np.sin(np.floor(zw / 3.0) * 12.9898) * 43758.5453) % 1.0
    lab[win & (((geo.win_hash + col_hash[None, :]) % 1.0) < street.lit)] = LIT

    rgb_t, nir_t, temp_t = _region_tables(scene)
    depth = np.where(facade, geo.zcol[None, :], geo.depth)
    oy, ox = rng.integers(0, h), rng.integers(0, w)
    hf = geo.tex_hf[oy:oy + h, ox:ox + w]
    lf = geo.tex_lf[oy:oy + h, ox:ox + w]
    albedo = rgb_t[lab]
    albedo[facade & ~win] = np.broadcast_to(street.colours[seg, geo.side][None], (h, w, 3))[facade & ~win]
    snow = scene.ground_snow
    albedo *= (1.0 + 0.1 * hf + 0.12 * (1 - 0.7 * snow) * lf)[..., None]
    nir = nir_t[lab]
    temp = temp_t[lab] + lf * ((0.5 + 2.0 * max(scene.solar, 0.0)) * (1 - 0.7 * snow)) * geo.ground_f
    emit = np.zeros((h, w, 3), f32)
    emit[lab == LIT] = (0.6, 0.5, 0.3)
    return Layers(depth, albedo, nir, temp, emit, lab == SKY, np.zeros((h, w), np.uint16),
                  np.zeros((h, w), np.uint8))


@dataclass
class Drawn:
    thing: Thing
    base: int
    box: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive) of drawn pixels
    drawn: int  # pixels drawn before nearer objects occluded it
    in_frame: float


def _draw_things(geo: Geometry, layers: Layers, things: list[Thing], ego: float) -> list[Drawn]:
    """Draw objects far to near into the id map; record each one's tight box and pixel count."""
    ids = layers.ids
    size = geo.size
    vis = [t for t in things if 2.0 < t.z - ego < 90.0]
    vis.sort(key=lambda t: -(t.z - ego))
    out = []
    for k, t in enumerate(vis):
        z = t.z - ego
        s = geo.f / z
        u0 = geo.cx + geo.f * t.x / z
        yg = geo.yh + geo.f * CAM_HEIGHT / z
        x0, x1, y0, y1 = _extent(t.parts)
        bx0, bx1 = u0 + x0 * s - 1, u0 + x1 * s + 1
        by0, by1 = yg - y1 * s - 1, yg - y0 * s + 1
        if bx1 < 0 or bx0 > size or by1 < 0 or by0 > size or (bx1 - bx0) < 1:
            continue
        base = 1 + k * PARTS_PER_OBJECT
        # contact shadow: an ellipse on the ground under the object (dimmed where the scene's
        # light is diffuse; see Scene.shadow)
        half_depth = (CLASSES[t.cls].footprint / 2) if t.cls else 0.3
        ry = geo.f * CAM_HEIGHT * half_depth / max(z * z - half_depth ** 2, 1.0)
        cv2.ellipse(layers.shade, (int(round(u0 + (x0 + x1) / 2 * s)), int(round(yg))),
                    (max(1, int(round((x1 - x0) / 2 * s * 1.15))), max(1, int(round(ry)))),
                    0, 0, 360, 1, -1)
        _raster(ids, t.parts, base, u0, yg, s)
        cx0, cy0 = max(int(np.floor(bx0)), 0), max(int(np.floor(by0)), 0)
        cx1, cy1 = min(int(np.ceil(bx1)) + 1, size), min(int(np.ceil(by1)) + 1, size)
        crop = ids[cy0:cy1, cx0:cx1]
        m = (crop >= base) & (crop < base + PARTS_PER_OBJECT)
        n = int(m.sum())
        if n == 0:
            continue
        rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
        box = (cx0 + int(cols[0]), cy0 + int(rows[0]), cx0 + int(cols[-1]) + 1, cy0 + int(rows[-1]) + 1)
        full = max((bx1 - bx0 - 2) * (by1 - by0 - 2), 1e-6)
        inside = max(0.0, min(bx1 - 1, size) - max(bx0 + 1, 0)) * max(0.0, min(by1 - 1, size) - max(by0 + 1, 0))
        out.append(Drawn(t, base, box, n, inside / full))
    return out


def _object_luts(drawn: list[Drawn], scene: Scene, ego: float, n_ids: int):
    """Per-part-id lookup tables: depth, albedo, NIR, temperature, emission."""
    depth = np.zeros(n_ids, np.float32)
    albedo = np.zeros((n_ids, 3), np.float32)
    nir = np.zeros(n_ids, np.float32)
    temp = np.zeros(n_ids, np.float32)
    emit = np.zeros((n_ids, 3), np.float32)
    for d in drawn:
        for j, part in enumerate(d.thing.parts):
            i = d.base + j
            role = ROLES[part.role]
            depth[i] = d.thing.z - ego
            albedo[i] = part.rgb
            nir[i] = part.nir if part.nir is not None else (
                role.nir if role.nir is not None else 0.15 + 0.7 * float(np.mean(part.rgb)))
            temp[i] = role_temperature(role, scene, heated=not d.thing.parked) + d.thing.t_jitter
            if role.lamp:
                emit[i] = part.rgb
    return depth, albedo, nir, temp, emit


def _lamp_pool(geo: Geometry, depth: np.ndarray, lights: list[Thing], ego: float) -> np.ndarray:
    """Illuminance from the street lamps on every surface point (inverse square with the cosine
    of a downward point source, 1 right below a lamp), so lamps light pools of road at night."""
    f32 = np.float32
    solid = depth < 1e5
    z = np.where(solid, depth, 0.0).astype(f32)
    x = ((np.arange(geo.size, dtype=f32) + 0.5 - geo.cx) / geo.f)[None, :] * z
    pool = np.zeros_like(z)
    h2 = LAMP_HEIGHT ** 2
    for p in lights:
        dz = z - (p.z - ego)
        dx = x - (p.x - np.sign(p.x) * LAMP_ARM)
        pool += (h2 / (dx * dx + dz * dz + h2)) ** 1.5
    return np.where(solid, pool, 0.0).astype(f32)


def build_layers(geo: Geometry, scene: Scene, street: Street, things: list[Thing], ego: float,
                 rng: np.random.Generator) -> tuple[Layers, list[Drawn]]:
    layers = _background(geo, scene, street, ego, rng)
    lights = poles(street, ego)
    drawn = _draw_things(geo, layers, things + lights, ego)
    n_ids = 1 + (max((d.base for d in drawn), default=0) + PARTS_PER_OBJECT)
    lut = _object_luts(drawn, scene, ego, n_ids)
    ids = layers.ids
    m = ids > 0
    shade = (layers.shade > 0) & geo.ground & ~m
    layers.albedo[shade] *= 1.0 - scene.shadow
    layers.temp[shade] -= max(scene.solar, 0.0) * SOLAR_LOAD * 0.3  # shaded ground stays cooler
    if m.any():
        sel = ids[m]
        layers.depth[m] = lut[0][sel]
        layers.albedo[m] = lut[1][sel] * (1.0 + 0.08 * geo.tex_hf[:geo.size, :geo.size][m])[:, None]
        layers.nir[m] = lut[2][sel]
        layers.temp[m] = lut[3][sel]
        layers.emit[m] = lut[4][sel]
        layers.sky &= ~m
    if scene.lamp > 0:
        layers.pool = _lamp_pool(geo, layers.depth, lights, ego)
    return layers, drawn


# ----------------------------------------------------------------------------- modalities


def _particles(geo: Geometry, scene: Scene, rng: np.random.Generator) -> np.ndarray:
    """Snow flakes / rain streaks: random points smeared along the fall direction, in [0, 1]."""
    h = w = geo.size
    n = int(scene.particles * h * w / 1000.0)
    p = np.zeros((h, w), np.float32)
    if n == 0:
        return p
    idx = rng.integers(0, h * w, n)
    p.flat[idx] = rng.uniform(0.4, 1.0, n).astype(np.float32)
    k = _particle_kernel(geo.size, scene.particle_length)
    return np.clip(cv2.filter2D(p, -1, k), 0, 1)


@lru_cache(maxsize=32)
def _particle_kernel(size: int, length: float) -> np.ndarray:
    ln = max(1, int(round(length * size)))
    r = max(1, int(round(size / 160)))
    k = np.zeros((ln + 2 * r + 1, 2 * r + 3), np.float32)
    cv2.line(k, (r + 1, r), (r + 1 + (ln // 6), r + ln - 1), 0.7 if length > 0 else 1.0,
             1 if length > 0 else 2 * r)
    return k


@lru_cache(maxsize=64)
def _sky_gradient(scene: Scene, size: int) -> np.ndarray:
    g = geometry(size).sky[:, :, None]
    lo, hi = np.asarray(scene.sky_rgb, np.float32), np.asarray(scene.sky_top_rgb, np.float32)
    return np.broadcast_to((1 - g) * lo + g * hi, (size, size, 3))


def render_rgb(geo: Geometry, scene: Scene, L: Layers, part: np.ndarray,
               rng: np.random.Generator) -> np.ndarray:
    """Visible camera: lit albedo + lamps, sky, Koschmieder fog, particles, glare, gain, noise.
    (Terms whose scene weight is zero are skipped: a shortcut, not a per-scene branch.)"""
    d = L.depth
    illum = scene.ambient * np.asarray(scene.light_rgb, np.float32)
    if scene.headlight > 0:
        hl = (scene.headlight * np.exp(-d / scene.headlight_range)) * geo.beam[None, :]
        J = L.albedo * (illum + hl[..., None])
    else:
        J = L.albedo * illum
    if scene.lamp > 0:
        if L.pool is not None:
            J += L.albedo * (L.pool * (LAMP_POOL * scene.lamp))[..., None] * LAMP_RGB
        J += L.emit * scene.lamp
    J[L.sky] = _sky_gradient(scene, geo.size)[L.sky]
    if scene.fog_beta > 0:
        t = np.exp(-scene.fog_beta * d)[..., None]
        A = np.asarray(scene.fog_rgb, np.float32) * (max(scene.ambient, 0.02) / 0.6)
        J = J * t + A * (1 - t)
    if scene.particles > 0:
        pp = part[..., None]
        J = J * (1 - pp) + pp * scene.particle_rgb
    if scene.glare > 0 and scene.lamp > 0:
        J += cv2.GaussianBlur(L.emit * (scene.lamp * scene.glare * 4.0), (0, 0), geo.size * 0.02)
    J = cv2.GaussianBlur(J, (0, 0), 0.5)
    img = J * (255.0 * scene.rgb_gain) + noise_like(geo, rng, 3) * scene.rgb_noise
    return np.clip(img, 0, 255).astype(np.uint8)


def render_thermal(geo: Geometry, scene: Scene, L: Layers, part: np.ndarray,
                   rng: np.random.Generator) -> np.ndarray:
    t = np.exp(-scene.fog_beta_thermal * L.depth)
    T = L.temp * t + scene.t_air * (1 - t)
    pt = part * scene.particle_thermal
    T = T * (1 - pt) + (scene.t_air - 2.0) * pt
    T = cv2.GaussianBlur(T, (0, 0), max(0.5, scene.thermal_blur * geo.size))
    # automatic gain: coldest percentile to hottest pixel (hot objects are few pixels and must
    # not saturate), with a minimum span so sensor noise is not blown up
    lo, hi = float(np.percentile(T[::3, ::3], 1.0)), float(T.max())
    span = max(hi - lo, 8.0)
    T = T + noise_like(geo, rng) * scene.thermal_noise
    return np.clip((T - lo) * (255.0 / span), 0, 255).astype(np.uint8)


GATE = (2.5, 6.0, 55.0, 95.0)  # range gate: opens, full, starts closing, closed (m)
GATED_GAIN = 1.6


def render_gated(geo: Geometry, scene: Scene, L: Layers, part: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    d = L.depth
    a, b, c, e = GATE
    gate = np.clip(np.minimum((d - a) / (b - a), (e - d) / (e - c)), 0, 1)
    active = L.nir * gate * np.exp(-2 * scene.fog_beta_nir * d) * scene.gated_power * (20.0 / np.maximum(d, 20.0))
    skyv = np.where(L.sky, 0.5, 0.0)
    passive = (L.nir + skyv) * scene.ambient * scene.gated_passive
    back = scene.gated_power * 0.25 * (np.exp(-2 * scene.fog_beta_nir * a) - np.exp(-2 * scene.fog_beta_nir * e))
    tf = np.exp(-scene.fog_beta_nir * d)
    G = active + passive * tf + back + (1 - tf) * scene.ambient * scene.gated_passive * 0.4
    G = G * (1 - part * 0.2)  # the gate rejects most of the light scattered by near flakes
    G = cv2.GaussianBlur(G.astype(np.float32), (0, 0), 0.6)
    # shot noise of the passive background: sunlight swamps the laser return by day
    sigma = 3.0 + 14.0 * scene.ambient * scene.gated_passive
    img = G * (255.0 * GATED_GAIN) + noise_like(geo, rng) * sigma
    return np.clip(img, 0, 255).astype(np.uint8)


MODALITIES: dict[str, Callable] = {"thermal": render_thermal, "gated": render_gated}


def check_modality(modality: str) -> str:
    if modality not in MODALITIES:
        raise DataError(f"unknown modality {reprlib.repr(modality)} (known: {', '.join(MODALITIES)})")
    return modality


def check_size(size: int) -> int:
    if not isinstance(size, (int, np.integer)) or not 32 <= int(size) <= 2048:
        raise DataError(f"image size must be an integer in 32..2048, got {reprlib.repr(size)}")
    return int(size)


def check_density(density: float | None) -> float:
    """The mean object count to place (None = DEFAULT_DENSITY); must be in 0..100."""
    if density is None:
        return DEFAULT_DENSITY
    if isinstance(density, bool) or not isinstance(density, (int, float)) or not 0 <= density <= 100:
        raise DataError(f"density must be a number in 0..100, got {reprlib.repr(density)}")
    return float(density)


# ----------------------------------------------------------------------------- frames


def render_frame(scene: Scene, things: list[Thing], street: Street, ego: float,
                 rng: np.random.Generator, size: int, modality: str,
                 classes: Sequence[str], name: str) -> Sample:
    """Render the world as seen from along-road position ``ego`` under ``scene``."""
    geo = geometry(size)
    L, drawn = build_layers(geo, scene, street, things, ego, rng)
    part = _particles(geo, scene, rng)
    rgb = render_rgb(geo, scene, L, part, rng)
    x = MODALITIES[modality](geo, scene, L, part, rng)
    obj = np.where(L.ids > 0, (L.ids.astype(np.int32) - 1) // PARTS_PER_OBJECT, -1)
    counts = np.bincount(obj[obj >= 0].ravel(), minlength=len(drawn) + 1)
    min_h = max(4.0, 0.04 * size)
    boxes, labels, tracks = [], [], []
    cls_index = {c: i for i, c in enumerate(classes)}
    for d in drawn:
        if d.thing.cls is None or d.thing.cls not in cls_index:
            continue
        k = (d.base - 1) // PARTS_PER_OBJECT
        visible = counts[k] / max(d.drawn, 1)
        x0, y0, x1, y1 = d.box
        if visible < MIN_VISIBLE or d.in_frame < MIN_IN_FRAME or (y1 - y0) < min_h or (x1 - x0) < 2:
            continue
        boxes.append(d.box)
        labels.append(cls_index[d.thing.cls])
        tracks.append(d.thing.track_id)
    sample = Sample(name=name, rgb=rgb, x=x, boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
                    labels=np.asarray(labels, np.int64), scene=scene.name,
                    track_ids=np.asarray(tracks, np.int64))
    return sample


def _seed_of(*parts) -> int:
    """A 63-bit seed from ints and strings (stable across runs and platforms)."""
    ints = [p if isinstance(p, int) else zlib.crc32(str(p).encode()) for p in parts]
    return int(np.random.SeedSequence(ints).generate_state(2, np.uint64)[0] >> np.uint64(1))


def render_sample(scene: str, seed: int, size: int = 256, modality: str = "thermal",
                  density: float | None = None, classes: Sequence[str] = DEFAULT_CLASSES,
                  name: str | None = None) -> Sample:
    """One still RGB-X pair of ``scene`` (a fresh random world); the same arguments always give
    the same pixels. ``density`` is the mean number of objects placed (some are then dropped as
    too small, occluded or out of frame); ``name`` defaults to ``SCENE_SEED``."""
    sc = get_scene(scene)
    size, modality, classes = check_size(size), check_modality(modality), check_classes(classes)
    dens = check_density(density)
    rng = np.random.default_rng(_seed_of(int(seed), scene))
    street = Street.random(rng)
    ego = float(rng.uniform(0, 2000))
    n = int(min(rng.poisson(dens), 4 * dens + 4))
    things = place(rng, classes, max(n, 1 if dens > 0 else 0), ego, [], 1, moving=False)
    s = render_frame(sc, things, street, ego, rng, size, modality, classes,
                     name or f"{scene}_{int(seed)}")
    s.track_ids = None
    return s


def split_counts(n: int, splits: dict[str, float] | None) -> list[tuple[str | None, int]]:
    """Split ``n`` items by fractions (largest remainder); None = one unsplit group."""
    if not splits:
        return [(None, n)]
    fr = dict(splits)
    if any((not isinstance(v, (int, float))) or v < 0 for v in fr.values()) or \
            abs(sum(fr.values()) - 1.0) > 1e-3:
        raise DataError(f"split fractions must be >= 0 and sum to 1, got {fr}")
    raw = {k: v * n for k, v in fr.items()}
    cnt = {k: int(np.floor(v)) for k, v in raw.items()}
    rest = n - sum(cnt.values())
    for k in sorted(raw, key=lambda k: -(raw[k] - cnt[k]))[:rest]:
        cnt[k] += 1
    return [(k, cnt[k]) for k in fr]


def check_scenes(scenes: Iterable[str]) -> list[str]:
    scenes = list(scenes)
    if not scenes:
        raise DataError(f"no scenes given (known: {', '.join(scene_names())})")
    for s in scenes:
        get_scene(s)
    return scenes


def dataset_plan(scenes: Sequence[str], per_scene: int, seed: int,
                 splits: dict[str, float] | None) -> list[tuple[str, str | None, int, str]]:
    """(scene, split, sample seed, name) for every image of a dataset; splits get their own
    seeds so no frame is shared between them."""
    scenes = check_scenes(scenes)
    if not isinstance(per_scene, (int, np.integer)) or per_scene < 1:
        raise DataError(f"per-scene count must be a positive integer, got {per_scene!r}")
    plan = []
    for sc in scenes:
        i = 0
        for split, n in split_counts(int(per_scene), splits):
            for _ in range(n):
                s = _seed_of(int(seed), split or "all", i)
                plan.append((sc, split, s, f"{sc}_{i:05d}"))
                i += 1
    return plan


def render_dataset(out: str | Path, scenes: Sequence[str], per_scene: int, size: int = 256,
                   modality: str = "thermal", seed: int = 0,
                   splits: dict[str, float] | None = None,
                   progress: Callable[[int, int, str], None] | None = None,
                   density: float | None = None, classes: Sequence[str] = DEFAULT_CLASSES,
                   force: bool = False, keep: Callable[[Sample], None] | None = None) -> Path:
    """Render ``per_scene`` stills of every scene into a paired-COCO dataset at ``out``.

    Everything is validated before the first pixel; the dataset appears atomically. ``keep`` is
    called with each sample (e.g. to collect a contact sheet) without a second render.
    """
    from scenarios.paired import check_out_dir, write_paired

    size, modality, classes = check_size(size), check_modality(modality), check_classes(classes)
    plan = dataset_plan(scenes, per_scene, seed, splits)
    check_density(density)
    check_out_dir(out, force)

    def gen():
        for sc, _split, s, name in plan:
            smp = render_sample(sc, s, size, modality, density, classes, name)
            if keep is not None:
                keep(smp)
            yield smp

    info = {"generator": "scenarios.world", "modality": modality, "size": size, "seed": int(seed),
            "scenes": list(dict.fromkeys(scenes)), "per_scene": int(per_scene),
            "splits": dict(splits) if splits else None, "density": density,
            "classes": list(classes)}
    return write_paired(out, gen(), classes, info, splits=(p[1] for p in plan), total=len(plan),
                        progress=progress, force=force)
