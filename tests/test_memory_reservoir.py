"""Reservoir: inclusion is uniform over the stream (chi-square that a biased sampler fails), and
the store keeps exactly what the policy decides, across a reopen."""
from __future__ import annotations

import numpy as np
from scipy.stats import chisquare

from memory import Store, StoreConfig
from memory.reservoir import ReservoirPolicy

N, CAP, TRIALS = 100, 10, 300  # expected inclusions per stream position: 300 * 10 / 100 = 30


def simulate(policy: ReservoirPolicy, n: int, cap: int, scene: str = "day") -> list[int]:
    """Stream positions (1-based) left in the reservoir after ``n`` offers."""
    kept = [0] * cap
    for k in range(1, n + 1):
        slot = policy.slot_for(scene, k, cap)
        if slot is not None:
            kept[slot] = k
    return kept


def inclusion_p(policy_of_seed) -> float:
    counts = np.zeros(N)
    for seed in range(TRIALS):
        for pos in simulate(policy_of_seed(seed), N, CAP):
            counts[pos - 1] += 1
    assert counts.sum() == TRIALS * CAP
    return float(chisquare(counts).pvalue)


class RecentBiased(ReservoirPolicy):
    """A plausible bug: replacing with probability 1.5 * cap / n over-keeps recent frames.
    (Measured power of this test: a factor 1.2 gives p ~ 2e-4, 1.1 is not detected.)"""

    def slot_for(self, scene, n, capacity):
        if n <= capacity:
            return n - 1
        rng = self._rng(scene, n)
        return int(rng.integers(0, capacity)) if rng.random() < min(1.0, 1.5 * capacity / n) else None


def test_inclusion_uniform_chi_square():
    assert inclusion_p(ReservoirPolicy) > 1e-3


def test_biased_sampler_fails_the_same_test():
    assert inclusion_p(RecentBiased) < 1e-3


def test_seeded_and_scene_independent():
    assert simulate(ReservoirPolicy(1), 200, 10) == simulate(ReservoirPolicy(1), 200, 10)
    assert simulate(ReservoirPolicy(1), 200, 10) != simulate(ReservoirPolicy(2), 200, 10)
    assert simulate(ReservoirPolicy(1), 200, 10, "a") != simulate(ReservoirPolicy(1), 200, 10, "b")


def test_store_keeps_what_the_policy_decides_across_reopen(tmp_path):
    cfg = StoreConfig(reservoir_capacity=5, seed=7)
    root = tmp_path / "agent"
    pos_of_frame = {}

    def stream(s: Store, start: int, stop: int) -> None:
        for k in range(start, stop + 1):
            fid = s.log_frame("d", k, float(k), "day", None, 0.0, False, "day")
            pos_of_frame[fid] = k
            will = s.reservoir.will_keep("day")
            assert s.reservoir.offer("day", fid, np.array([k, -k], np.float32)) == will

    with Store.open(root, config=cfg) as s:
        stream(s, 1, 40)
    with Store.open(root) as s:  # a restart in mid-stream does not change the draws
        stream(s, 41, 90)
        items = s.reservoir.items("day")
        assert s.reservoir.counts() == {"day": {"items": 5, "capacity": 5, "seen": 90}}
    kept = [pos_of_frame[it.frame_id] for it in items]
    assert kept == simulate(ReservoirPolicy(7), 90, 5)
    assert [it.offered_n for it in items] == kept
    assert all(it.features.tolist() == [p, -p] for it, p in zip(items, kept))
    assert items[0].features.dtype == np.float32  # pooled features kept exactly


def test_an_offer_made_with_the_frame_row_keeps_the_same_draws(tmp_path):
    """log_frame(reservoir=...) offers in the row's own transaction: the same items as a separate offer."""
    cfg = StoreConfig(reservoir_capacity=5, seed=7)
    kept = {}
    for joint in (False, True):
        with Store.open(tmp_path / str(joint), config=cfg) as s:
            for k in range(1, 61):
                vec = np.array([k, -k], np.float32)
                if joint:
                    s.log_frame("d", k, float(k), "day", None, 0.0, False, "day", reservoir=("day", vec))
                else:
                    s.reservoir.offer("day", s.log_frame("d", k, float(k), "day", None, 0.0, False, "day"), vec)
            kept[joint] = [(it.frame_id, it.offered_n, it.features.tolist()) for it in s.reservoir.items("day")]
            assert s.reservoir.counts()["day"]["seen"] == 60
    assert kept[True] == kept[False] and len(kept[True]) == 5


def test_an_offer_without_a_scene_name_is_refused_before_anything_is_written(tmp_path):
    import pytest

    from memory.errors import StoreError

    with Store.open(tmp_path / "agent") as s:
        for scene in (None, ""):
            with pytest.raises(StoreError, match="non-empty name"):
                s.log_frame("d", 1, 1.0, None, None, 0.0, False, "day", reservoir=(scene, np.zeros(2, np.float32)))
            with pytest.raises(StoreError, match="non-empty name"):
                s.reservoir.offer(scene, 1, np.zeros(2, np.float32))
        assert s.reservoir.counts() == {} and s.frame_count() == 0


def test_offer_writes_the_rows_the_select_then_update_offer_wrote(tmp_path):
    """The one-statement offer (UPDATE ... RETURNING) leaves the tables as the former SELECT,
    INSERT/UPDATE offer did: counts, capacities kept per scene after a config change, items."""
    from memory.blobs import encode_npy
    from memory.reservoir import offer

    def reference(conn, policy, scene, frame_id, features, capacity):
        row = conn.execute("SELECT seen, capacity FROM reservoir_scenes WHERE scene = ?", [scene]).fetchone()
        if row is None:
            conn.execute("INSERT INTO reservoir_scenes(scene, seen, capacity) VALUES (?, 0, ?)", [scene, capacity])
            seen = 0
        else:
            seen, capacity = row
        n = seen + 1
        conn.execute("UPDATE reservoir_scenes SET seen = ? WHERE scene = ?", [n, scene])
        slot = policy.slot_for(scene, n, capacity)
        if slot is None:
            return False
        conn.execute("INSERT OR REPLACE INTO reservoir(scene, slot, frame_id, features, offered_n) "
                     "VALUES (?, ?, ?, ?, ?)", [scene, slot, frame_id, encode_npy(features), n])
        return True

    tables = {}
    for name, fn in (("new", offer), ("old", reference)):
        with Store.open(tmp_path / name, config=StoreConfig(reservoir_capacity=4, seed=3)) as s:
            for k in range(1, 80):
                if k == 40:
                    s.update_config(reservoir_capacity=7)  # "fog" starts after this, "day" keeps 4
                scene = "day" if k % 3 or k < 40 else "fog"
                fid = s.log_frame("d", k, float(k), scene, None, 0.0, False, "day")
                with s._write() as c:
                    fn(c, s.policy, scene, fid, np.array([k, k / 7], np.float32), s.config.reservoir_capacity)
            tables[name] = [s.conn.execute(f"SELECT * FROM {t} ORDER BY 1, 2").fetchall()
                            for t in ("reservoir_scenes", "reservoir")]
    assert tables["new"] == tables["old"]
    assert [r[2] for r in tables["new"][0]] == [4, 7] and len(tables["new"][1]) == 11
