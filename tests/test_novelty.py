"""Novelty monitor: scores, calibration, hysteresis, metrics, persistence, buffer clustering.

All data is synthetic and seeded: known scenes are Gaussian blobs in a 16-d "pooled feature"
space with confident logits; the novel scene is a blob elsewhere with flat logits.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from adapt.agent.conditions import find_conditions, split_conditions
from adapt.novelty.hysteresis import ENTER, EXIT, Hysteresis, HysteresisConfig, segments
from adapt.novelty.monitor import SCORES, MonitorConfig, NoveltyMonitor, compare_scores
from adapt.novelty.metrics import auroc, detect_at_known_tpr, evaluate_scores, fpr_at_tpr, threshold_at_tpr
from detector.errors import ModelError

D, C = 16, 3


class World:
    """Known classes: means mus[c], unit noise, logits +4 on the true class. Novel: a mean far from
    all known ones and logits with no dominant class."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.mus = self.rng.normal(0.0, 3.0, (C, D))
        self.novel_mu = self.rng.normal(0.0, 3.0, D)

    def known(self, n: int):
        y = self.rng.integers(0, C, n)
        x = self.mus[y] + self.rng.normal(0.0, 1.0, (n, D))
        z = self.rng.normal(0.0, 1.0, (n, C))
        z[np.arange(n), y] += 4.0
        return {"logits": z, "features": x, "labels": y}

    def novel(self, n: int):
        x = self.novel_mu + self.rng.normal(0.0, 1.0, (n, D))
        return {"logits": self.rng.normal(0.0, 1.0, (n, C)), "features": x}


def inputs(d):
    return {"logits": d["logits"], "features": d["features"]}


@pytest.fixture(scope="module")
def world():
    w = World(0)
    return w, w.known(1500), w.known(2000), w.known(4000), w.novel(2000)


def fitted(name, train, val=None, **cfg):
    mon = NoveltyMonitor(MonitorConfig(score=name, **cfg)).fit(**train)
    if val is not None:
        mon.calibrate(**inputs(val))
    return mon


# ----------------------------------------------------------------------------- scores
@pytest.mark.parametrize("name", sorted(SCORES))
def test_calibration_hits_target_tpr_on_held_out_known(world, name):
    _, train, val, test, _ = world
    for tpr in (0.95, 0.9):
        mon = fitted(name, train)
        mon.calibrate(**inputs(val), tpr=tpr)
        assert mon.calibration_["tpr_achieved"] >= tpr
        accepted = np.mean(~mon.predict(**inputs(test)))
        assert abs(accepted - tpr) < 0.02, (name, tpr, accepted)


@pytest.mark.parametrize("name", sorted(SCORES))
def test_each_score_separates_shift_and_not_same_distribution(world, name):
    _, train, _, test, novel = world
    mon = fitted(name, train)
    known_s, novel_s = mon.score(**inputs(test)), mon.score(**inputs(novel))
    assert known_s.shape == (4000,) and novel_s.shape == (2000,)
    assert auroc(known_s, novel_s) > 0.9
    same = mon.score(**inputs(World(0).known(2000)))  # same generator, other frames
    assert abs(auroc(known_s, same) - 0.5) < 0.05


def test_scores_follow_their_definitions():
    z = np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    msp = SCORES["msp"]().fit(logits=z)
    p = np.exp(2) / (np.exp(2) + 2)
    np.testing.assert_allclose(msp.score(logits=z), [1 - p, 2 / 3])
    energy = SCORES["energy"](temperature=2.0).fit(logits=z)
    np.testing.assert_allclose(energy.score(logits=z), -2.0 * np.log(np.exp(z / 2).sum(axis=1)))
    # knn: distance to the k-th neighbour; mahalanobis: min over classes
    bank = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    knn = SCORES["knn"](neighbors=2, normalize=False).fit(features=bank)
    np.testing.assert_allclose(knn.score(features=[[1.0, 0.0]]), [np.sqrt(2)])
    small = SCORES["knn"](max_bank=100, seed=3).fit(features=np.random.default_rng(0).normal(size=(1500, 4)))
    assert small.bank_.shape == (100, 4)
    rng = np.random.default_rng(1)
    x = np.r_[rng.normal(0, 1, (200, 2)), rng.normal(0, 1, (200, 2)) + [10, 0]]
    maha = SCORES["mahalanobis"](normalize=False).fit(features=x, labels=np.r_[np.zeros(200, int), np.ones(200, int)])
    s = maha.score(features=[maha.means_[0], maha.means_[1], [5.0, 0.0]])
    assert s[0] == pytest.approx(0, abs=1e-9) and s[1] == pytest.approx(0, abs=1e-9) and s[2] > 10


def test_monitor_refuses_inputs_of_another_width_until_refit(world):
    _, train, val, _, _ = world
    mon = fitted("msp", train, val)
    grown = np.c_[val["logits"], np.zeros(len(val["logits"]))]  # classifier grew by one class
    with pytest.raises(ModelError, match="refit"):
        mon.score(logits=grown)
    mon.fit(logits=np.c_[train["logits"], np.zeros(len(train["logits"]))])
    assert not hasattr(mon, "threshold_")  # a refit drops the old calibration
    mon.calibrate(logits=grown)
    with pytest.raises(ModelError, match="16-dim"):
        fitted("knn", train).score(features=np.zeros((2, 8)))


@pytest.mark.parametrize("name", ["mahalanobis", "knn"])
def test_feature_scores_read_only_their_columns(tmp_path, world, name):
    """The pooled vector carries the last map's average and the style statistics; a monitor with
    ``columns`` scores on its slice alone (junk elsewhere changes nothing) and keeps it on disk."""
    _, train, val, test, _ = world
    junk = np.random.default_rng(1)

    def wide(d):
        return {**d, "features": np.c_[junk.normal(size=(len(d["features"]), 5)), d["features"]]}

    plain = fitted(name, train, val)
    mon = fitted(name, wide(train), wide(val), columns=[5, 5 + D])
    np.testing.assert_allclose(mon.score(**inputs(wide(test))), plain.score(**inputs(test)))
    mon.save(tmp_path, "m")
    again = NoveltyMonitor.load(tmp_path, "m")
    assert again.config.columns == [5, 5 + D]
    np.testing.assert_allclose(again.score(**inputs(wide(test))), plain.score(**inputs(test)))
    with pytest.raises(ModelError, match="columns 5:21"):
        mon.score(features=test["features"])  # a vector without the style part


@pytest.mark.parametrize("name", ["mahalanobis", "knn"])
def test_zscore_columns_keep_a_few_small_unit_columns_from_drowning(tmp_path, name):
    """Novelty that lives only in a few columns of their own units (image statistics beside
    style statistics): L2-normalised together with the rest it is lost; standardised on their
    own (``zscore_columns``) it is found, and the fitted mean/std survive a save and load."""
    rng = np.random.default_rng(3)

    def frames(n, shift):
        style = 10.0 + rng.normal(0.0, 1.0, (n, D))  # the same for known and novel frames
        image = 0.01 * (rng.normal(0.0, 1.0, (n, 3)) + shift) - 5.0  # tiny units, large offset
        return np.c_[style, image]

    train, val, known, novel = frames(1500, 0.0), frames(500, 0.0), frames(500, 0.0), frames(500, 4.0)

    def auc(**cfg):
        mon = NoveltyMonitor(MonitorConfig(score=name, **cfg)).fit(features=train)
        mon.calibrate(features=val)
        return mon, evaluate_scores({"s": mon.score(features=known)}, {"s": mon.score(features=novel)})["s"]["auroc"]

    _, together = auc()
    mon, apart = auc(columns=[0, D], zscore_columns=[D, D + 3])
    assert together < 0.75 and apart > 0.95, (together, apart)
    mon.save(tmp_path, "m")
    again = NoveltyMonitor.load(tmp_path, "m")
    assert again.config.zscore_columns == [D, D + 3]
    np.testing.assert_allclose(again.score(features=novel), mon.score(features=novel))
    with pytest.raises(ModelError, match="columns 0:16, 16:19"):
        mon.score(features=novel[:, :D])
    with pytest.raises(ValueError, match="overlap"):
        MonitorConfig(columns=[0, D], zscore_columns=[D - 1, D + 3])


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="unknown novelty score"):
        MonitorConfig(score="odin")
    with pytest.raises(ValueError, match="k <= n"):
        MonitorConfig(k=9, n=8)
    with pytest.raises(ValueError, match="smoothing"):
        HysteresisConfig(smoothing="kalman")
    with pytest.raises(ValueError, match="start < stop"):
        MonitorConfig(columns=[4, 4])
    with pytest.raises(ValueError, match="logits"):
        NoveltyMonitor(MonitorConfig(score="energy")).fit(features=np.zeros((3, 2)))


# ----------------------------------------------------------------------------- metrics
def test_metrics_on_hand_made_case():
    known = np.arange(1, 11) / 10.0  # 0.1 .. 1.0
    novel = np.array([0.35, 0.65, 0.75, 0.85, 0.95])
    # catching 4 of 5 novel needs t = 0.65 -> known 0.7, 0.8, 0.9, 1.0 flagged
    assert fpr_at_tpr(known, novel, tpr=0.8) == pytest.approx(0.4)
    # catching all novel (any tpr > 0.8 with 5 frames) needs t = 0.35 -> 7 known flagged
    assert fpr_at_tpr(known, novel, tpr=0.95) == pytest.approx(0.7)
    assert fpr_at_tpr([0.0, 0.1], [0.5, 0.9]) == 0.0
    assert auroc([0.0, 0.1], [0.5, 0.9]) == 1.0 and auroc([0.5, 0.9], [0.0, 0.1]) == 0.0
    # the monitor's threshold: smallest known score with >= 95 % of known at or below it
    assert threshold_at_tpr(np.arange(1, 21), 0.95) == 19
    assert threshold_at_tpr(np.arange(1, 21), 0.9) == 18
    assert detect_at_known_tpr(np.arange(1, 21), [18.5, 19.5, 30, 40]) == 0.75
    out = evaluate_scores({"a": known, "b": -known}, {"a": novel, "b": -novel}, tpr=0.8)
    assert out["a"]["fpr@0.8"] == pytest.approx(0.4) and out["a"]["n_known"] == 10
    assert out["b"]["auroc"] == pytest.approx(1 - out["a"]["auroc"])
    with pytest.raises(ValueError, match="score names differ"):
        evaluate_scores({"a": known}, {"b": novel})


def test_compare_scores_fits_every_available_score(world):
    _, train, _, test, novel = world
    out = compare_scores(
        train_logits=train["logits"], train_features=train["features"], train_labels=train["labels"],
        known_logits=test["logits"], known_features=test["features"],
        novel_logits=novel["logits"], novel_features=novel["features"],
    )
    assert sorted(out) == sorted(SCORES)
    for name, r in out.items():
        assert r["auroc"] > 0.9 and r["fpr95"] < 0.5 and r["n_novel"] == 2000, (name, r)
    only_logits = compare_scores(train_logits=train["logits"], known_logits=test["logits"],
                                 novel_logits=novel["logits"])
    assert sorted(only_logits) == ["energy", "msp"]


# ----------------------------------------------------------------------------- hysteresis
def test_hysteresis_k_of_n_and_m_semantics_on_crafted_sequence():
    h = Hysteresis(0.5, HysteresisConfig(k=3, n=5, m=2, smoothing="none"))
    seq = [1, 0, 1, 0, 1,  # 3 of the last 5 over at frame 4 -> enter, onset 0
           0, 1, 0, 0,  # under, over (resets the run), under, under -> exit at frame 8
           1, 1, 0, 0, 0, 1, 0, 1]  # never 3 of 5 again: the old segment's flags were cleared
    st = h.run(seq)
    assert [(s.index, s.event) for s in st if s.event] == [(4, ENTER), (8, EXIT)]
    assert st[4].onset == 0 and st[4].segment == 0 and st[3].state == "known"
    assert [s.state for s in st[4:9]] == ["unknown"] * 4 + ["known"]
    assert [s.over for s in st[:5]] == [True, False, True, False, True]
    assert segments(st) == [(4, 8)]


def test_hysteresis_one_segment_for_long_stretch_none_for_spikes():
    rng = np.random.default_rng(3)
    known = rng.normal(0.0, 1.0, 3000)
    thr = threshold_at_tpr(known[:1000], 0.95)
    # isolated spikes (some huge: energy/mahalanobis are unbounded) and 5 % noise over threshold
    spikes = known[1000:].copy()
    spikes[::25] = 50.0
    spikes[7::25] = 1e6
    h = Hysteresis(thr)  # defaults: median smoothing, k=5 of n=8, m=5
    st = h.run(spikes)
    assert np.mean(spikes > thr) > 0.08  # the input does cross the threshold often, one frame at a time
    assert not [s for s in st if s.event], "isolated spikes opened a segment"
    # one long unknown stretch between known stretches, with noise: exactly one segment
    stream = np.r_[rng.normal(0, 1, 200), rng.normal(4, 1, 300), rng.normal(0, 1, 200)]
    st = Hysteresis(thr).run(stream)
    segs = segments(st)
    assert len(segs) == 1
    start, end = segs[0]
    assert 200 <= start <= 215 and 500 <= end <= 515
    # the same with EMA smoothing and a stream that ends while unknown
    st = Hysteresis(thr, HysteresisConfig(smoothing="ema", alpha=0.5)).run(stream[:450])
    assert len(segments(st)) == 1 and segments(st)[0][1] == 450


def test_hysteresis_state_round_trip_resumes_identically():
    rng = np.random.default_rng(4)
    stream = np.r_[rng.normal(0, 1, 50), rng.normal(4, 1, 30), rng.normal(0, 1, 40)]
    whole = Hysteresis(1.6).run(stream)
    h = Hysteresis(1.6)
    h.run(stream[:60])  # stop mid-segment, persist as JSON, resume
    resumed = Hysteresis.from_state(json.loads(json.dumps(h.to_state()))).run(stream[60:])
    assert resumed == whole[60:]


# ----------------------------------------------------------------------------- persistence
@pytest.mark.parametrize("name", sorted(SCORES))
def test_save_load_round_trip_gives_identical_scores(tmp_path, world, name):
    _, train, val, test, _ = world
    mon = fitted(name, train, val, k=4, n=6, smoothing="ema", alpha=0.3)
    mon.info["scenes"] = ["day", "night", "dusk"]
    path = mon.save(tmp_path / "models")
    assert path.name == "monitor.json"
    back = NoveltyMonitor.load(tmp_path / "models")
    assert back.config == mon.config and back.info == mon.info
    assert back.threshold_ == mon.threshold_ and back.calibration_ == mon.calibration_
    assert np.array_equal(back.score(**inputs(test)), mon.score(**inputs(test)))
    assert back.hysteresis().config == mon.hysteresis().config


def test_load_rejects_missing_and_corrupt_files(tmp_path, world):
    _, train, val, _, _ = world
    with pytest.raises(FileNotFoundError):
        NoveltyMonitor.load(tmp_path)
    first = fitted("knn", train, val)
    first.save(tmp_path)
    with pytest.raises(TypeError):  # not JSON-able: nothing on disk changes
        NoveltyMonitor(MonitorConfig(score="msp"), info={"bad": object()}).fit(logits=train["logits"]).save(tmp_path)
    assert NoveltyMonitor.load(tmp_path).config.score == "knn"
    mon = fitted("mahalanobis", train, val)
    mon.save(tmp_path)  # overwriting removes the old arrays file
    (arrays,) = tmp_path.glob("monitor.*.safetensors")
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == sorted(["monitor.json", arrays.name])
    assert NoveltyMonitor.load(tmp_path).config.score == "mahalanobis"
    good = arrays.read_bytes()
    arrays.write_bytes(good[:-8])
    with pytest.raises(ModelError, match="checksum"):
        NoveltyMonitor.load(tmp_path)
    arrays.write_bytes(good)
    meta = json.loads((tmp_path / "monitor.json").read_text())
    meta["config"]["score"] = "odin"
    (tmp_path / "monitor.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="config is invalid"):
        NoveltyMonitor.load(tmp_path)
    (tmp_path / "monitor.json").write_text("{not json")
    with pytest.raises(ModelError, match="unreadable"):
        NoveltyMonitor.load(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == files  # no temp files left behind


# ----------------------------------------------------------------------------- clustering
def blob(rng, n, mu, d=32):
    return rng.normal(0.0, 1.0, (n, d)) + mu


def test_split_conditions_finds_two_separated_blobs():
    rng = np.random.default_rng(5)
    base = np.r_[10.0, np.zeros(31)]
    fog, snow = base, base + np.r_[0.0, 8.0, np.zeros(30)]
    x = np.r_[blob(rng, 120, snow), blob(rng, 120, fog)]
    times = np.r_[np.arange(120, 240), np.arange(120)]  # fog frames came first in time
    split = find_conditions(x, times)
    assert split.n_conditions == 2 and split.silhouette >= 0.3
    assert np.array_equal(split.labels, np.r_[np.ones(120), np.zeros(120)])  # label 0 = earliest
    assert split.spans == [(0.0, 119.0), (120.0, 239.0)]
    three = np.r_[x, blob(rng, 80, base + np.r_[0.0, 0.0, 8.0, np.zeros(29)])]
    assert np.bincount(split_conditions(three)).tolist() == [120, 120, 80]


def test_split_conditions_keeps_one_blob_whole():
    for seed in range(3):
        rng = np.random.default_rng(seed)
        one = blob(rng, 240, np.r_[10.0, np.zeros(31)])
        split = find_conditions(one, np.arange(240.0))
        assert split.n_conditions == 1 and not split.labels.any(), split.reason
    # too few frames for two conditions of min_size each: one condition, no fitting
    small = find_conditions(np.random.default_rng(0).normal(size=(15, 4)), min_size=10)
    assert small.n_conditions == 1 and small.bic == {}


def test_split_conditions_merges_a_piece_that_alternates_with_another_in_time():
    """Two blobs whose frames come and go in runs of 2-3 (a kind of street inside one scene) are
    one condition; the same blobs one after the other are two, also when two streams' frames
    interleave in time."""
    rng = np.random.default_rng(3)
    base = np.r_[10.0, np.zeros(31)]
    a, b = blob(rng, 160, base), blob(rng, 160, base + np.r_[0.0, 8.0, np.zeros(30)])
    assert find_conditions(np.r_[a, b], np.arange(320.0)).n_conditions == 2
    pattern = np.tile(np.r_[np.zeros(3), np.ones(2)], 64).astype(bool)  # a a a b b ...
    x = np.empty((320, 32))
    x[~pattern], x[pattern] = np.r_[a, blob(rng, 32, base)], b[:128]
    split = find_conditions(x, np.arange(320.0))
    assert split.n_conditions == 1 and not split.labels.any() and "merged" in split.reason, split.reason
    kept = find_conditions(x, np.arange(320.0), min_run=1.0)  # no merging: the blobs are apart
    assert kept.n_conditions == 2
    # two cars at the same times, one a then b, the other b then a: per stream the runs are long
    cars = np.r_[a[:80], b[:80], b[80:], a[80:]]
    times = np.r_[np.arange(160.0), np.arange(160.0)]
    streams = ["car1"] * 160 + ["car2"] * 160
    two = find_conditions(cars, times, streams=streams)
    assert two.n_conditions == 2 and np.bincount(two.labels).tolist() == [160, 160], two.reason
    assert find_conditions(cars, times).n_conditions == 1  # as one stream, a and b alternate frame by frame
    with pytest.raises(ValueError, match="stream names"):
        find_conditions(cars, times, streams=streams[:-1])


def test_mahalanobis_embed_makes_its_distance_euclidean():
    rng = np.random.default_rng(0)
    x = np.r_[rng.normal(0, 1, (200, 6)), rng.normal(3, 2, (200, 6))]
    mon = NoveltyMonitor(MonitorConfig(score="mahalanobis", normalize=False)).fit(
        features=x, labels=np.r_[np.zeros(200, int), np.ones(200, int)])
    e, mu = mon.embed(x[:50]), mon.embed(mon.scorer_.means_)
    d2 = ((e[:, None, :] - mu[None, :, :]) ** 2).sum(-1).min(axis=1)
    assert np.allclose(d2, mon.score(features=x[:50]), rtol=1e-6, atol=1e-8)
    assert NoveltyMonitor(MonitorConfig(score="msp")).fit(logits=rng.normal(size=(10, 3))).embed(x) is None


@pytest.mark.parametrize("cfg", [{}, {"normalize": False}, {"columns": [3, 15]},
                                 {"columns": [3, 15], "zscore_columns": [15, 20]},
                                 {"zscore_columns": [4, 9]}, {"zscore_columns": [4, 9], "normalize": False}])
def test_mahalanobis_one_frame_path_gives_the_batch_paths_bits(cfg):
    """The agent's one-frame preparation gives exactly _prep's array, so a frame's score is the
    same float as before (float32 and float64 frames; NaN in a column no score reads), and it
    leaves every refusal to _prep."""
    rng = np.random.default_rng(4)
    train = np.c_[rng.normal(0, 1, (300, 14)) + rng.integers(0, 3, (300, 1)), 5.0 + 0.1 * rng.normal(0, 1, (300, 6))]
    mon = NoveltyMonitor(MonitorConfig(score="mahalanobis", **cfg)).fit(features=train, labels=rng.integers(0, 3, 300))
    sc = mon.scorer_
    test = np.r_[rng.normal(0, 1, (40, 20)) * 3, train[:10]]
    odd = test[:5].copy()
    odd[:, :cfg.get("columns", [0])[0]] = np.nan
    for x in (test, test.astype(np.float32), odd):
        for i in range(len(x)):
            one = x[i:i + 1]
            fast = sc._prep_one(one)
            assert fast is not None and fast.dtype == np.float64
            np.testing.assert_array_equal(fast, sc._prep(one))
        scores = np.concatenate([mon.score(features=x[i:i + 1]) for i in range(len(x))])
        sc._prep_one = lambda f: None  # the batch path alone, as every frame was scored before
        try:
            np.testing.assert_array_equal(scores, np.concatenate([mon.score(features=x[i:i + 1]) for i in range(len(x))]))
        finally:
            del sc._prep_one
        np.testing.assert_allclose(scores, mon.score(features=x), rtol=1e-9)
    bad = test[:1].copy()
    bad[0, 5] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        mon.score(features=bad)
    with pytest.raises(ModelError):  # too narrow: the fast path hands it to the checks
        mon.score(features=test[:1, :8])
    assert sc._prep_one(test[:1].astype(int)) is None and sc._prep_one(test[:2]) is None and sc._prep_one(bad) is None
    np.testing.assert_array_equal(mon.score(features=test[:1].astype(int)), mon.score(features=test[:1].astype(int).tolist()))
