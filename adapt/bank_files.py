"""Files of an accepted adaptation and how a running model picks them up (hot reload).

An accepted job is ONE bank-registry entry (kind "fusion", so registering is atomic): its file
is the new fusion set; its metrics name the grown classifier file and the recalibrated monitor
(each with its sha256). The newest active entry that carries a classifier decides the
classifier and monitor the agent uses; with none active the base models' own are used.
"""
from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field
from pathlib import Path

from safetensors import safe_open
from safetensors.torch import load_file, save_file

from adapt.novelty.monitor import NoveltyMonitor
from detector.checkpoint import add_set_file, file_sha256
from detector.classifier import SceneClassifier
from detector.errors import ModelError
from detector.model import RGBXDetector
from memory.errors import StoreError
from memory.store import BankEntry, Store
from detector.files import atomic_write

SET_KIND = "fusion"


def save_classifier(classifier: SceneClassifier, path: Path) -> str:
    """Classifier weights + scene names in one safetensors file (atomic); returns its sha256."""
    state = {k: v.detach().cpu().contiguous() for k, v in classifier.state_dict().items()}
    meta = {"scenes": json.dumps(list(classifier.scenes)), "in_features": str(classifier.in_features)}
    atomic_write(path, lambda tmp: save_file(state, str(tmp), metadata=meta))
    return file_sha256(path)


def load_classifier(path: Path, in_features: int) -> SceneClassifier:
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
        scenes = json.loads(meta["scenes"])
        dims = int(meta["in_features"])
    except (OSError, KeyError, ValueError) as e:
        raise ModelError(f"{path}: not a classifier file ({e})") from None
    if dims != in_features:
        raise ModelError(f"{path}: classifier takes {dims}-d features, the RGB backbone gives {in_features}")
    clf = SceneClassifier(dims, scenes)
    clf.load_state_dict(load_file(str(path)), strict=True)
    return clf


def _checked(path: Path, sha: str, what: str) -> Path:
    if not path.is_file():
        raise StoreError(f"{path}: {what} file of a bank entry is missing")
    if file_sha256(path) != sha:
        raise StoreError(f"{path}: {what} file does not match its recorded sha256 (corrupt)")
    return path


def newest_classifier_entry(entries: list[BankEntry]) -> BankEntry | None:
    """The active entry whose classifier (and monitor) the agent uses: the newest that has one."""
    with_cls = [e for e in entries if "classifier_file" in e.metrics]
    return max(with_cls, key=lambda e: (e.created, e.id), default=None)


def current_classifier_scenes(store: Store, entries: list[BankEntry], models_dir: Path) -> list[str]:
    """Scene names of the classifier the bank decides now (the base models' own when no entry
    carries one): what a job must have grown from, or its registration would drop a scene."""
    newest = newest_classifier_entry(entries)
    if newest is None:
        return list(json.loads((Path(models_dir) / "classifier.json").read_text())["scenes"])
    if "classifier_scenes" in newest.metrics:
        scenes = list(newest.metrics["classifier_scenes"])
    else:
        with safe_open(str(store.root / newest.metrics["classifier_file"]), "pt") as f:
            scenes = list(json.loads((f.metadata() or {})["scenes"]))
    return renamed(scenes, entries)


def renamed(scenes: list[str], entries: list[BankEntry]) -> list[str]:
    """`rgbx bank rename` renames registry rows, not the scene names inside classifier files:
    map each set's trained name to its current one (or routing never finds it)."""
    scenes = list(scenes)
    for e in entries:
        old = e.metrics.get("trained_as")
        if old and old != e.name and old in scenes and e.name not in scenes:
            scenes[scenes.index(old)] = e.name
    return scenes


@dataclass
class BankState:
    """What of the registry a model currently holds: loaded set refs and the classifier source."""

    version: int = -1
    sets: dict[str, str] = field(default_factory=dict)  # name -> "name@version" loaded from the store
    classifier_ref: str | None = None


class BankSync:
    """Keeps a model (and its monitor) in step with the store's active bank entries."""

    def __init__(self, model: RGBXDetector, base_monitor: NoveltyMonitor | None):
        self.model = model
        self.base_sets = set(model.sets)
        self.base_classifier = copy.deepcopy(model.classifier)
        self.base_monitor = base_monitor
        self.monitor = base_monitor
        self.state = BankState()

    def sync(self, store: Store, force: bool = False, version: int | None = None) -> bool:
        """Load what changed since the last call; True if anything did. Cheap when nothing did.
        ``version``: the bank version the caller has just read (saves reading it again)."""
        version = store.bank.version() if version is None else int(version)
        if version == self.state.version and not force:
            return False
        entries = [e for e in store.bank.active(SET_KIND) if e.name not in self.base_sets]
        wanted = {e.name: e for e in entries}
        for name in [n for n in self.state.sets if n not in wanted]:
            self.model.remove_set(name)
            del self.state.sets[name]
        for name, e in wanted.items():
            if self.state.sets.get(name) != e.ref:
                add_set_file(self.model, store.bank.verify(e), name=name, replace=name in self.model.sets)
                self.state.sets[name] = e.ref
        self._sync_classifier(store, entries)
        self.state.version = version
        return True

    def _sync_classifier(self, store: Store, entries: list[BankEntry]) -> None:
        newest = newest_classifier_entry(entries)
        ref = None if newest is None else newest.ref
        if ref == self.state.classifier_ref:
            return
        if newest is None:
            clf, monitor = copy.deepcopy(self.base_classifier), self.base_monitor
        else:
            m = newest.metrics
            cpath = _checked(store.root / m["classifier_file"], m["classifier_sha256"], "classifier")
            mpath = _checked(store.root / m["monitor_file"], m["monitor_sha256"], "monitor")
            clf = load_classifier(cpath, self.model.pooled_dim)
            monitor = NoveltyMonitor.load(mpath.parent, mpath.stem)
            clf.scenes[:] = renamed(clf.scenes, entries)
        self.model.classifier = clf.to(self.model.device)
        self.model.set_trainable("none")
        self.monitor = monitor
        self.state.classifier_ref = ref
