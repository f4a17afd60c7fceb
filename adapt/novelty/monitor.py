"""Novelty monitor: per-frame scores saying how far a frame is from every known scene.

Why several scores: on this machine the ranking flipped with the backbone (DESIGN section 8:
MSP/energy won with a well-trained RGB backbone, Mahalanobis with a weak one), so every score
stays available behind one interface and the default is chosen from `rgbx monitor eval` evidence.

Convention everywhere: HIGHER score = MORE novel. A frame is known when score <= threshold_, and
the threshold is calibrated on known-scene VALIDATION frames so that `tpr` of them (95 % by
default) are accepted as known. Temporal logic lives in `adapt.novelty.hysteresis`, metrics in
`adapt.novelty.metrics`, buffer clustering in `adapt.agent.conditions`. Pure numpy/scikit-learn: logits and
pooled features come in as arrays, no model code here.

Stored beside the models as `<name>.json` (config, scalars, calibration, name and sha256 of the
arrays file) plus `<name>.<sha16>.safetensors` (arrays); no pickle. After the scene classifier grows, refit the monitor
on all known scenes (the new one included) and recalibrate: a monitor fitted for K classes
refuses logits with another width.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar, Sequence

import numpy as np
from safetensors.numpy import load_file, save
from scipy.special import logsumexp
from sklearn.covariance import LedoitWolf
from sklearn.neighbors import NearestNeighbors

from adapt.config import DEFAULT_SCORE
from adapt.novelty.hysteresis import Hysteresis, HysteresisConfig
from adapt.novelty.metrics import evaluate_scores, threshold_at_tpr
from adapt.errors import ConfigError, strict_kwargs
from detector.errors import ModelError
from detector.files import atomic_write, write_json

FORMAT = "rgbx-novelty-monitor"
FORMAT_VERSION = 1


# --------------------------------------------------------------------------------- inputs
def _logits(logits, what: str) -> np.ndarray:
    if logits is None:
        raise ValueError(f"{what} needs scene-classifier logits")
    z = np.asarray(logits, dtype=np.float64)
    if z.ndim != 2 or z.shape[0] == 0 or z.shape[1] < 2:
        raise ValueError(f"{what} needs logits of shape (frames, classes>=2), got {z.shape}")
    if not np.isfinite(z).all():
        raise ValueError(f"{what}: logits contain NaN or inf")
    return z


def _features(features, what: str, normalize: bool) -> np.ndarray:
    if features is None:
        raise ValueError(f"{what} needs pooled features")
    x = np.asarray(features, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"{what} needs features of shape (frames, dims), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{what}: features contain NaN or inf")
    if normalize:
        x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    return x


def _columns(columns) -> list[int] | None:
    if columns is None:
        return None
    c = [int(v) for v in columns]
    if len(c) != 2 or not 0 <= c[0] < c[1]:
        raise ConfigError(f"feature columns must be [start, stop) with 0 <= start < stop, got {list(columns)}")
    return c


def _check_width(got: int, fitted: int, what: str, kind: str) -> None:
    if got != fitted:
        raise ModelError(
            f"novelty monitor ({what}) was fitted on {fitted}-{kind} inputs, got {got}: "
            "refit and recalibrate the monitor after the classifier or backbone changes"
        )


# --------------------------------------------------------------------------------- scores
class NoveltyScore:
    """Common sklearn-style interface. Subclasses set `name`, `needs` ("logits" or "features"),
    `params` (constructor arguments, JSON-able) and the fitted attributes they persist: `_scalars`
    (JSON) and `_arrays` (safetensors). Fitted state lives in attributes ending in `_`."""

    name: ClassVar[str]
    needs: ClassVar[str]
    params: ClassVar[tuple[str, ...]] = ()
    _scalars: ClassVar[tuple[str, ...]] = ()
    _arrays: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def from_config(cls, config: "MonitorConfig") -> "NoveltyScore":
        return cls(**{p: getattr(config, p) for p in cls.params})

    def get_params(self) -> dict[str, Any]:
        return {p: getattr(self, p) for p in self.params}

    def _state_arrays(self) -> tuple[str, ...]:
        return self._arrays

    @property
    def is_fitted(self) -> bool:
        return all(hasattr(self, a) for a in self._scalars + self._state_arrays())

    def _require_fitted(self) -> None:
        if not self.is_fitted:
            raise ValueError(f"novelty score {self.name!r} is not fitted; call fit() first")

    def fit(self, logits=None, features=None, labels=None) -> "NoveltyScore":
        raise NotImplementedError

    def score(self, logits=None, features=None) -> np.ndarray:
        raise NotImplementedError

    def get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        self._require_fitted()
        scalars = {a: getattr(self, a) for a in self._scalars}
        arrays = {a: np.ascontiguousarray(getattr(self, a)) for a in self._state_arrays()}
        return scalars, arrays

    def set_state(self, scalars: dict[str, Any], arrays: dict[str, np.ndarray]) -> "NoveltyScore":
        names = self._state_arrays()
        missing = [a for a in self._scalars if a not in scalars] + [a for a in names if a not in arrays]
        if missing:
            raise ModelError(f"novelty score {self.name!r} state lacks {missing}")
        for a in self._scalars:
            setattr(self, a, scalars[a])
        for a in names:
            setattr(self, a, np.asarray(arrays[a]))
        return self


class _LogitScore(NoveltyScore):
    needs = "logits"
    params = ("temperature",)
    _scalars = ("n_classes_",)

    def __init__(self, temperature: float = 1.0):
        if not temperature > 0:
            raise ConfigError(f"temperature must be > 0, got {temperature}")
        self.temperature = float(temperature)

    def fit(self, logits=None, features=None, labels=None) -> "_LogitScore":
        self.n_classes_ = int(_logits(logits, self.name).shape[1])
        return self

    def _scaled(self, logits) -> np.ndarray:
        self._require_fitted()
        z = _logits(logits, self.name)
        _check_width(z.shape[1], self.n_classes_, self.name, "class")
        return z / self.temperature


class MSPScore(_LogitScore):
    """1 - max softmax probability (Hendrycks & Gimpel): unsure classifier = novel frame."""

    name = "msp"

    def score(self, logits=None, features=None) -> np.ndarray:
        z = self._scaled(logits)
        return 1.0 - np.exp(z.max(axis=1) - logsumexp(z, axis=1))


class EnergyScore(_LogitScore):
    """Energy -T*logsumexp(logits/T) (Liu et al. 2020): low total evidence = novel frame."""

    name = "energy"

    def score(self, logits=None, features=None) -> np.ndarray:
        return -self.temperature * logsumexp(self._scaled(logits), axis=1)


class _FeatureScore(NoveltyScore):
    """Features are read as two parts: ``columns`` (L2-normalised when ``normalize``) and
    ``zscore_columns`` (standardised by their training mean and std, fitted state ``zmean_``/
    ``zstd_``), concatenated. Why two: image statistics have units of their own and are a few
    columns next to a hundred style columns; L2-normalising them together drowned them (the
    unseen fog went from AUROC 1.000 to 0.66, docs/results/novelty-style.md)."""

    needs = "features"
    columns: list[int] | None = None
    zscore_columns: list[int] | None = None

    def _state_arrays(self) -> tuple[str, ...]:
        return self._arrays + (("zmean_", "zstd_") if self.zscore_columns is not None else ())

    def _prep(self, features, fit: bool = False) -> np.ndarray:
        x, z = features, None
        if features is not None and (self.columns is not None or self.zscore_columns is not None):
            x = np.asarray(features)
            need = max(c[1] for c in (self.columns, self.zscore_columns) if c is not None)
            if x.ndim != 2 or x.shape[1] < need:
                spans = ", ".join(f"{c[0]}:{c[1]}" for c in (self.columns, self.zscore_columns) if c is not None)
                raise ModelError(f"novelty score {self.name!r} uses feature columns {spans}, "
                                 f"got features of shape {x.shape}: refit the monitor after the model changes")
            if self.zscore_columns is not None:
                a, b = self.zscore_columns
                z = _features(x[:, a:b], self.name, normalize=False)
                keep = np.r_[0:a, b:x.shape[1]] if self.columns is None else np.r_[self.columns[0]:self.columns[1]]
                x = x[:, keep]
            elif self.columns is not None:
                x = x[:, self.columns[0]:self.columns[1]]
        x = _features(x, self.name, self.normalize)
        if z is None:
            return x
        if fit:
            self.zmean_, self.zstd_ = z.mean(axis=0), np.maximum(z.std(axis=0), 1e-6)
        return np.concatenate([x, (z - self.zmean_) / self.zstd_], axis=1)

    def _prep_one(self, features) -> np.ndarray | None:
        """One frame prepared as ``_prep`` prepares it, the same (1, D) float64 bits, in a few
        numpy calls (the agent scores frame by frame); None for anything but a finite float
        (1, D) array that has the columns, so ``_prep`` runs and raises its own error."""
        x = features
        if not isinstance(x, np.ndarray) or x.ndim != 2 or x.shape[0] != 1 or x.dtype.kind != "f":
            return None
        v, cols, zc = x[0], self.columns, self.zscore_columns
        if max([c[1] for c in (cols, zc) if c is not None] + [0]) > v.shape[0]:
            return None
        if zc is None:
            u = (v if cols is None else v[cols[0]:cols[1]]).astype(np.float64)[None]
        else:
            keep = (v[:zc[0]], v[zc[1]:]) if cols is None else (v[cols[0]:cols[1]],)
            u = np.concatenate((*keep, v[zc[0]:zc[1]]), dtype=np.float64)[None]
        k = u.shape[1] - (0 if zc is None else zc[1] - zc[0])
        if k == 0 or not np.isfinite(u).all():
            return None
        if self.normalize:  # np.linalg.norm's own sum for real rows, without its dispatch
            w = u[:, :k]
            w /= np.maximum(np.sqrt(np.add.reduce(w * w, axis=1, keepdims=True)), 1e-12)
        if zc is not None:
            u[:, k:] -= self.zmean_
            u[:, k:] /= self.zstd_
        return u


class MahalanobisScore(_FeatureScore):
    """Squared Mahalanobis distance to the NEAREST known class mean, with one covariance shared by
    all classes and Ledoit-Wolf shrinkage (Lee et al. 2018): pooled features are high-dimensional
    and a known scene has few frames, so the plain sample covariance is singular."""

    name = "mahalanobis"
    params = ("normalize", "columns", "zscore_columns")
    _scalars = ("shrinkage_",)
    _arrays = ("classes_", "means_", "precision_")

    def __init__(self, normalize: bool = True, columns: Sequence[int] | None = None,
                 zscore_columns: Sequence[int] | None = None):
        self.normalize = bool(normalize)
        self.columns, self.zscore_columns = _columns(columns), _columns(zscore_columns)

    def fit(self, logits=None, features=None, labels=None) -> "MahalanobisScore":
        x = self._prep(features, fit=True)
        if x.shape[0] < 2:
            raise ValueError("mahalanobis needs at least 2 training frames")
        y = np.zeros(x.shape[0], dtype=np.int64) if labels is None else np.asarray(labels).ravel()
        if y.shape[0] != x.shape[0]:
            raise ValueError(f"mahalanobis: {x.shape[0]} feature rows but {y.shape[0]} labels")
        if not np.issubdtype(y.dtype, np.integer):
            raise ValueError(f"mahalanobis labels must be integer scene ids, got dtype {y.dtype}")
        classes, idx = np.unique(y, return_inverse=True)
        means = np.stack([x[idx == c].mean(axis=0) for c in range(classes.size)])
        lw = LedoitWolf(assume_centered=True).fit(x - means[idx])
        self.classes_ = classes.astype(np.int64)
        self.means_ = means
        self.precision_ = lw.precision_
        self.shrinkage_ = float(lw.shrinkage_)
        return self._cache()

    def set_state(self, scalars, arrays) -> "MahalanobisScore":
        return super().set_state(scalars, arrays)._cache()

    def _cache(self) -> "MahalanobisScore":
        # the class-mean terms do not depend on the frame: computed once, not per frame
        self._mu_t = np.ascontiguousarray(self.means_.T)
        self._quad_mu = np.einsum("cd,cd->c", self.means_ @ self.precision_, self.means_)
        return self

    def embed(self, features) -> np.ndarray:
        """Features in the space where this score's distance is Euclidean (prepared, then whitened
        by the shared precision): frames of two known scenes are as far apart there as it sees them."""
        self._require_fitted()
        x = self._prep(features)
        _check_width(x.shape[1], self.means_.shape[1], self.name, "dim")
        return x @ np.linalg.cholesky(self.precision_)

    def score(self, logits=None, features=None) -> np.ndarray:
        self._require_fitted()
        x = self._prep_one(features)
        if x is None:
            x = self._prep(features)
        _check_width(x.shape[1], self.means_.shape[1], self.name, "dim")
        # d_c(x) = x'Px - 2 mu_c'Px + mu_c'P mu_c, all classes at once without an (N, C, D) temp
        px = x @ self.precision_
        quad_x = np.einsum("nd,nd->n", px, x)
        d = quad_x[:, None] - 2.0 * px @ self._mu_t + self._quad_mu[None, :]
        return np.maximum(d.min(axis=1), 0.0)


class KNNScore(_FeatureScore):
    """Distance to the k-th nearest known training frame (Sun et al. 2022) on L2-normalised
    features: no Gaussian assumption, so it copes with scenes that are not one blob."""

    name = "knn"
    params = ("neighbors", "normalize", "max_bank", "seed", "columns", "zscore_columns")
    _arrays = ("bank_",)

    def __init__(self, neighbors: int = 5, normalize: bool = True, max_bank: int = 5000, seed: int = 0,
                 columns: Sequence[int] | None = None, zscore_columns: Sequence[int] | None = None):
        if neighbors < 1 or max_bank < 1:
            raise ConfigError(f"knn needs neighbors >= 1 and max_bank >= 1, got {neighbors}, {max_bank}")
        self.neighbors, self.normalize = int(neighbors), bool(normalize)
        self.max_bank, self.seed = int(max_bank), int(seed)
        self.columns, self.zscore_columns = _columns(columns), _columns(zscore_columns)

    def fit(self, logits=None, features=None, labels=None) -> "KNNScore":
        x = self._prep(features, fit=True)
        if x.shape[0] > self.max_bank:  # a seeded subsample keeps per-frame queries cheap
            keep = np.sort(np.random.default_rng(self.seed).choice(x.shape[0], self.max_bank, replace=False))
            x = x[keep]
        if x.shape[0] < self.neighbors:
            raise ValueError(f"knn with neighbors={self.neighbors} needs that many training frames, got {x.shape[0]}")
        arrays = {"bank_": x}
        if self.zscore_columns is not None:
            arrays.update(zmean_=self.zmean_, zstd_=self.zstd_)
        return self.set_state({}, arrays)

    def set_state(self, scalars, arrays) -> "KNNScore":
        super().set_state(scalars, arrays)
        self.bank_ = np.asarray(self.bank_, dtype=np.float64)
        self.nn_ = NearestNeighbors(n_neighbors=self.neighbors).fit(self.bank_)
        return self

    def score(self, logits=None, features=None) -> np.ndarray:
        self._require_fitted()
        x = self._prep(features)
        _check_width(x.shape[1], self.bank_.shape[1], self.name, "dim")
        dist, _ = self.nn_.kneighbors(x, n_neighbors=self.neighbors)
        return dist[:, -1]


SCORES: dict[str, type[NoveltyScore]] = {c.name: c for c in (MSPScore, EnergyScore, MahalanobisScore, KNNScore)}


# --------------------------------------------------------------------------------- monitor
@dataclass
class MonitorConfig(HysteresisConfig):
    """Which score, the calibration target and the temporal logic (k, n, m, smoothing, alpha,
    window: see HysteresisConfig). temperature: msp/energy; normalize: L2-normalise pooled
    features for mahalanobis/knn; neighbors/max_bank/seed: knn (the bank is a seeded subsample of
    at most max_bank training frames: about 1.5 ms per frame at 3000 x 576-d on one core);
    columns: [start, stop) of the pooled vector the feature scores read L2-normalised (None =
    all outside zscore_columns; the base fit sets the model's style statistics,
    ``RGBXDetector.style_columns``); zscore_columns: [start, stop) read standardised instead (the
    base fit sets the image statistics, ``RGBXDetector.image_columns``)."""

    score: str = DEFAULT_SCORE
    tpr: float = 0.95
    temperature: float = 1.0
    normalize: bool = True
    neighbors: int = 5
    max_bank: int = 5000
    seed: int = 0
    columns: list[int] | None = None
    zscore_columns: list[int] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.score not in SCORES:
            raise ConfigError(f"unknown novelty score {self.score!r}; choose from {sorted(SCORES)}")
        if not 0.0 < self.tpr < 1.0:
            raise ConfigError(f"calibration tpr must be in (0, 1), got {self.tpr}")
        self.columns = _columns(self.columns)
        self.zscore_columns = _columns(self.zscore_columns)
        if self.columns and self.zscore_columns and max(self.columns[0], self.zscore_columns[0]) < min(
                self.columns[1], self.zscore_columns[1]):
            raise ConfigError(f"feature columns {self.columns} and zscore columns {self.zscore_columns} overlap")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MonitorConfig":
        return cls(**strict_kwargs(cls, d, "monitor config"))


class NoveltyMonitor:
    """One score plus its calibrated threshold. Fitted state: scorer_, threshold_, calibration_.
    `info` is free-form JSON the caller may fill (e.g. the known scene names) and is saved too."""

    def __init__(self, config: MonitorConfig | None = None, info: dict[str, Any] | None = None):
        self.config = config or MonitorConfig()
        self.info: dict[str, Any] = dict(info or {})

    @property
    def needs(self) -> str:
        """"logits" or "features": which input `score()` needs for this config."""
        return SCORES[self.config.score].needs

    def fit(self, logits=None, features=None, labels=None) -> "NoveltyMonitor":
        """Fit the score on known-scene TRAINING frames (labels = scene ids, used by mahalanobis).
        Drops any previous calibration: a refitted score needs a new threshold."""
        self.scorer_ = SCORES[self.config.score].from_config(self.config).fit(logits, features, labels)
        for a in ("threshold_", "calibration_"):
            self.__dict__.pop(a, None)
        return self

    def _require(self, attr: str, step: str) -> None:
        if not hasattr(self, attr):
            raise ValueError(f"novelty monitor has no {attr}; call {step}() first")

    def score(self, logits=None, features=None) -> np.ndarray:
        """Raw per-frame novelty scores, shape (frames,), higher = more novel."""
        self._require("scorer_", "fit")
        return self.scorer_.score(logits=logits, features=features)

    def embed(self, features) -> np.ndarray | None:
        """Features in the score's own metric space (mahalanobis: whitened), or None for scores
        with no such space; the agent splits a buffer into conditions there."""
        self._require("scorer_", "fit")
        embed = getattr(self.scorer_, "embed", None)
        return None if embed is None else embed(features)

    def calibrate(self, logits=None, features=None, tpr: float | None = None) -> float:
        """Set threshold_ on known-scene VALIDATION frames (not the training frames: knn and
        mahalanobis are optimistic on those) so that a fraction `tpr` of them score <= threshold_."""
        tpr = self.config.tpr if tpr is None else float(tpr)
        s = self.score(logits=logits, features=features)
        self.threshold_ = threshold_at_tpr(s, tpr)
        self.calibration_ = {
            "tpr_target": tpr, "tpr_achieved": float(np.mean(s <= self.threshold_)),
            "frames": int(s.size), "score_mean": float(s.mean()), "score_std": float(s.std()),
        }
        return self.threshold_

    def predict(self, logits=None, features=None) -> np.ndarray:
        """Per-frame over-threshold flags on RAW scores (no temporal logic)."""
        self._require("threshold_", "calibrate")
        return self.score(logits=logits, features=features) > self.threshold_

    def hysteresis(self) -> Hysteresis:
        """A fresh temporal tracker (one per stream) at the calibrated threshold."""
        self._require("threshold_", "calibrate")
        return Hysteresis(self.threshold_, self.config)

    # --- persistence ---------------------------------------------------------------------
    def to_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(JSON-able meta, arrays). Needs a fitted monitor; calibration is optional."""
        self._require("scorer_", "fit")
        scalars, arrays = self.scorer_.get_state()
        meta = {
            "format": FORMAT, "version": FORMAT_VERSION, "config": asdict(self.config),
            "scalars": scalars, "threshold": getattr(self, "threshold_", None),
            "calibration": getattr(self, "calibration_", None), "info": self.info,
        }
        return meta, arrays

    @classmethod
    def from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> "NoveltyMonitor":
        if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
            raise ModelError(f"not a {FORMAT} v{FORMAT_VERSION} state (format={meta.get('format')!r}, "
                             f"version={meta.get('version')!r})")
        try:
            config = MonitorConfig.from_dict(meta["config"])
        except (KeyError, TypeError, ValueError) as e:
            raise ModelError(f"novelty monitor config is invalid: {e}") from None
        mon = cls(config, info=meta.get("info") or {})
        mon.scorer_ = SCORES[config.score].from_config(config).set_state(meta.get("scalars") or {}, arrays)
        if meta.get("threshold") is not None:
            mon.threshold_ = float(meta["threshold"])
            mon.calibration_ = meta.get("calibration")
        return mon

    def save(self, directory: str | os.PathLike, name: str = "monitor") -> Path:
        """Write `<name>.<sha16>.safetensors` (arrays, named by content) then `<name>.json`, each
        atomically. The JSON rename is the one commit point: a crash before it leaves
        the previous monitor loadable; older arrays files are removed after it. Returns the JSON
        path."""
        meta, arrays = self.to_state()
        json.dumps(meta)  # not JSON-able (e.g. a bad `info`) -> fail before touching the disk
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        json_path = d / f"{name}.json"
        data = save(arrays)  # bytes first: the file is named by its content
        sha = hashlib.sha256(data).hexdigest()
        arr_path = atomic_write(d / f"{name}.{sha[:16]}.safetensors", lambda tmp: tmp.write_bytes(data))
        meta["arrays"] = {"file": arr_path.name, "sha256": sha}
        write_json(json_path, meta, indent=2, sort_keys=True)
        for old in d.glob(f"{name}.*.safetensors"):
            if old != arr_path:
                old.unlink(missing_ok=True)
        return json_path

    @classmethod
    def load(cls, directory: str | os.PathLike, name: str = "monitor") -> "NoveltyMonitor":
        json_path = Path(directory) / f"{name}.json"
        if not json_path.is_file():
            raise FileNotFoundError(f"no novelty monitor at {json_path}")
        try:
            meta = json.loads(json_path.read_text())
            arr_path = json_path.parent / meta["arrays"]["file"]
            want = meta["arrays"]["sha256"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ModelError(f"{json_path}: unreadable novelty monitor ({e})") from None
        if not arr_path.is_file():
            raise ModelError(f"{json_path}: its arrays file {arr_path.name} is missing")
        if _sha256(arr_path) != want:
            raise ModelError(f"{arr_path}: checksum does not match {json_path.name} (partial write?)")
        try:
            arrays = load_file(str(arr_path))
        except Exception as e:  # safetensors raises its own error types
            raise ModelError(f"{arr_path}: unreadable arrays ({e})") from None
        return cls.from_state(meta, arrays)


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# --------------------------------------------------------------------------------- evidence
def compare_scores(
    *,
    train_logits=None, train_features=None, train_labels=None,
    known_logits=None, known_features=None,
    novel_logits=None, novel_features=None,
    names: Sequence[str] | None = None,
    config: MonitorConfig | None = None,
    tpr: float = 0.95,
) -> dict[str, dict[str, float]]:
    """Fit each score on the training frames and compare it on held-out known vs novel frames:
    {name: {auroc, fpr95, detect_at_known_tpr, n_known, n_novel}} (see adapt.novelty.metrics).
    names=None: every score whose input (logits or features) is given for all three splits."""
    have = {
        "logits": all(a is not None for a in (train_logits, known_logits, novel_logits)),
        "features": all(a is not None for a in (train_features, known_features, novel_features)),
    }
    names = [n for n in SCORES if have[SCORES[n].needs]] if names is None else list(names)
    base = asdict(config or MonitorConfig())
    known, novel = {}, {}
    for n in names:
        if n not in SCORES:
            raise ConfigError(f"unknown novelty score {n!r}; choose from {sorted(SCORES)}")
        mon = NoveltyMonitor(MonitorConfig(**{**base, "score": n}))
        mon.fit(logits=train_logits, features=train_features, labels=train_labels)
        known[n] = mon.score(logits=known_logits, features=known_features)
        novel[n] = mon.score(logits=novel_logits, features=novel_features)
    return evaluate_scores(known, novel, tpr=tpr)
