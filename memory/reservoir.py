"""Known-scene replay reservoir: per scene, a fixed number of slots filled by Algorithm R.

Why Algorithm R: after n frames of a scene have been offered, every one of them is in the
reservoir with the same probability capacity / n, whatever the stream's length, so replay for
classifier retraining is a uniform sample of everything the agent saw of that scene (not the most
recent minutes). The random draw for the n-th offer is a pure function of (seed, scene, n), so the
decision survives process restarts: a store reopened after a crash keeps sampling the same way.
Each item keeps its pooled features inline so retraining the classifier needs no image decode.
"""
from __future__ import annotations

import functools
import hashlib
import sqlite3
from dataclasses import dataclass

import numpy as np

from memory.blobs import decode_npy, encode_npy
from memory.errors import StoreError


@functools.lru_cache(maxsize=256)
def _scene_key(scene: str) -> int:
    return int.from_bytes(hashlib.sha256(scene.encode()).digest()[:8], "little")


@dataclass(frozen=True)
class ReservoirPolicy:
    """Algorithm R with a stateless, seeded draw per offer."""

    seed: int = 0

    def _rng(self, scene: str, n: int) -> np.random.Generator:
        """A generator of its own for the n-th offer (for policies that need more than one draw)."""
        return np.random.default_rng([self.seed, _scene_key(scene), n])

    def _draw(self, scene: str, n: int) -> int:
        """A uniform integer in [0, n) for the n-th offer: 64 hashed bits mod n (a bias under
        n / 2**64). One BLAKE2b call, where a seeded NumPy generator cost about 15 us an offer:
        once a scene's reservoir is full, every frame of it pays this."""
        h = hashlib.blake2b(b"%d/%d/%d" % (self.seed, _scene_key(scene), n), digest_size=8).digest()
        return int.from_bytes(h, "little") % n

    def slot_for(self, scene: str, n: int, capacity: int) -> int | None:
        """Slot for the n-th (1-based) offer of ``scene``, or None if it is not kept."""
        if n <= capacity:
            return n - 1
        j = self._draw(scene, n)
        return j if j < capacity else None


@dataclass
class ReservoirItem:
    scene: str
    slot: int
    frame_id: int
    features: np.ndarray
    offered_n: int  # the item's position in its scene's stream (1-based)


def check_scene(scene) -> str:
    """A reservoir's scene: a non-empty name (a NULL key would open a new reservoir per offer)."""
    if not isinstance(scene, str) or not scene:
        raise StoreError(f"reservoir offer: the scene must be a non-empty name, got {scene!r}")
    return scene


def offer(conn: sqlite3.Connection, policy: ReservoirPolicy, scene: str, frame_id: int,
          features: np.ndarray, capacity: int) -> bool:
    """Offer one frame inside the caller's write transaction; True if it was kept."""
    check_scene(scene)
    # one statement counts the offer and reads the count back (a scene keeps the capacity it started with)
    row = conn.execute("UPDATE reservoir_scenes SET seen = seen + 1 WHERE scene = ? RETURNING seen, capacity",
                       [scene]).fetchone()
    if row is None:
        conn.execute("INSERT INTO reservoir_scenes(scene, seen, capacity) VALUES (?, 1, ?)",
                     [scene, capacity])
        n = 1
    else:
        n, capacity = row
    slot = policy.slot_for(scene, n, capacity)
    if slot is None:
        return False
    conn.execute("INSERT OR REPLACE INTO reservoir(scene, slot, frame_id, features, offered_n) "
                 "VALUES (?, ?, ?, ?, ?)", [scene, slot, frame_id, encode_npy(features), n])
    return True


def items(conn: sqlite3.Connection, scene: str | None = None) -> list[ReservoirItem]:
    sql = "SELECT scene, slot, frame_id, features, offered_n FROM reservoir"
    rows = conn.execute(sql + (" WHERE scene = ? ORDER BY slot" if scene is not None
                               else " ORDER BY scene, slot"),
                        [scene] if scene is not None else []).fetchall()
    return [ReservoirItem(r[0], r[1], r[2], decode_npy(r[3], f"reservoir {r[0]}/{r[1]}"), r[4])
            for r in rows]


def counts(conn: sqlite3.Connection) -> dict[str, dict[str, int]]:
    """Per scene: items kept, capacity, frames offered."""
    rows = conn.execute(
        "SELECT s.scene, s.capacity, s.seen, COUNT(r.slot) FROM reservoir_scenes s "
        "LEFT JOIN reservoir r ON r.scene = s.scene GROUP BY s.scene ORDER BY s.scene").fetchall()
    return {r[0]: {"items": r[3], "capacity": r[1], "seen": r[2]} for r in rows}


class Reservoirs:
    """``store.reservoir``: one fixed-size sample of known-scene frames per scene (replay)."""

    def __init__(self, store):
        self._store = store

    def offer(self, scene: str, frame_id: int, features: np.ndarray) -> bool:
        """Offer a known-scene frame to its scene's reservoir (Algorithm R); True if kept.

        ``features``: the pooled classifier features (kept inline, in their own dtype)."""
        s = self._store
        with s._write("reservoir offer") as c:
            return offer(c, s.policy, scene, frame_id, np.asarray(features), s.config.reservoir_capacity)

    def will_keep(self, scene: str) -> bool:
        """Whether the next offer of ``scene`` will be kept (the draw is deterministic), so the
        agent can store images only for frames that the reservoir (or a candidate) keeps."""
        s = self._store

        def q(c):
            r = c.execute("SELECT seen, capacity FROM reservoir_scenes WHERE scene = ?", [scene]).fetchone()
            seen, cap = r if r else (0, s.config.reservoir_capacity)
            return s.policy.slot_for(scene, seen + 1, cap) is not None
        return s._read(q)

    def items(self, scene: str | None = None) -> list[ReservoirItem]:
        """Items (scene, slot, frame_id, features, offered_n) of one scene or all."""
        return self._store._read(lambda c: items(c, scene))

    def counts(self) -> dict[str, dict[str, int]]:
        """``{scene: {"items", "capacity", "seen"}}``."""
        return self._store._read(counts)
