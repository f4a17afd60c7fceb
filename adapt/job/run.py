"""The adaptation job: labels -> cached frozen features -> a new fusion set -> grown classifier
-> recalibrated monitor -> gate -> (refit on every frame) -> bank.

Each step writes its result into the job's work folder (``AGENT/jobs/ID/``) before the next
starts, so a crashed or failed job resumes where it stopped when retried. Nothing reaches the
bank until the last step registers ONE entry (set file + classifier + monitor, all hashed), so a
crash anywhere leaves the bank as it was.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import importlib.util
import json
import shutil
import time as _time
from collections import Counter
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from adapt.novelty.base_fit import REPLAY_FILE, Replay, load_base_monitor
from adapt.bank_files import SET_KIND, current_classifier_scenes, load_classifier, save_classifier
from adapt.job.params import JobParams
from adapt.job.gate import GateRules, GateScores, decide
from adapt.job.labels import ground_truth, pseudo_labels, pseudo_quality
from adapt.novelty.monitor import NoveltyMonitor
from detector.cache import FeatureCache
from detector.checkpoint import add_set_file, file_sha256, save_set
from detector.config import get_preset
from detector.data import prepare_samples
from detector.errors import ModelError
from detector.model import RGBXDetector
from detector.train_classifier import classifier_top1, train_classifier
from detector.train_detector import train_x_norm
from detector.train_fusion import score_set_on_cache, train_fusion_set
from memory.store import BankEntry, Job, Store
from scenarios.sample import Sample
from detector.files import atomic_folder, atomic_write, write_json

STEPS = ("labels", "cache", "train", "classifier", "monitor", "gate", "refit", "register")
SET_FILE = "set.safetensors"  # the trained set, in the job folder and in its bank entry
ADOPTED_FILE = "adopted.safetensors"  # a copy of the unknown-scene set, when the gate keeps that
REFIT_FILE = "refit_set.safetensors"  # the accepted recipe trained again on every buffered frame (JobConfig.refit)
# the candidate of JobConfig.xnorm_x_only: a fresh set that hands the X maps on unchanged (its conv init's name)
X_ONLY = "x-passthrough"

StepHook = Callable[[str], None]  # called with a step's name before it runs (tests inject crashes)


# what a reopened candidate carries while it buffers for a refinement (Agent.step, store.candidates.reopen)
REOPEN_KEYS = ("refine", "seen_at_reopen")


def back_to_adapted(store: Store, cand_id: int, **info) -> None:
    """The candidate's buffer backs a bank entry again. Every way back (a job done, a refinement
    rejected, a stretch too short to refine) leaves the same info: the reopening marks dropped,
    ``info`` merged into the rest."""
    kept = {k: v for k, v in store.candidates.get(cand_id).info.items() if k not in REOPEN_KEYS}
    store.candidates.close(cand_id, "adapted", kept | info)


class ClassifierConflict(Exception):
    """Another job registered a grown classifier after this one grew its own from the old one."""


class JobRejected(Exception):
    pass


def _dump(path: Path, obj) -> None:
    write_json(path, obj, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


def _load(path: Path):
    return json.loads(path.read_text())


class AdaptationJob:
    """Runs one claimed job against a model that holds the current bank (it is modified)."""

    def __init__(self, store: Store, job: Job, owner: str, model: RGBXDetector, models_dir: Path,
                 log: Callable[[str], None] | None = None, before_step: StepHook | None = None):
        self.store, self.job, self.owner, self.model = store, job, owner, model
        self.before_step = before_step
        self.models_dir = Path(models_dir)
        params = JobParams.from_dict(job.params, model.config.fallback)
        self.cfg, self.fallback = params.job, params.fallback
        # the set the agent detects this scene with until the job lands (its frames are unknown)
        self.unknown_set = params.unknown_set
        # a refinement trains the next version of a scene a job made (its candidate, reopened);
        # its working set must not overwrite the bank's current one until the gate has compared them
        self.refine = params.refine
        self.name = self.refine or f"new-{job.id}"  # the scene: classifier class and bank entry name
        self.set_name = f"{self.refine}-r{job.id}" if self.refine else self.name  # in the job's model
        self.dir = store.root / "jobs" / str(job.id)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._log = log or (lambda line: None)
        self._beat = 0.0
        self.seconds: dict[str, float] = {}
        self.metrics: dict = {}  # filled step by step: a rejected job reports what its steps found

    # ---- plumbing ---------------------------------------------------------------------------
    def log(self, line: str) -> None:
        self.store.jobs.log(self.job.id, line)
        self._log(f"job {self.job.id}: {line}")

    def heartbeat(self, *_args) -> None:
        now = _time.monotonic()
        if now - self._beat > min(5.0, self.store.config.lease_s / 3):
            self.store.jobs.heartbeat(self.job.id, self.owner)
            self._beat = now

    def run(self) -> dict:
        self.metrics = metrics = {"scene": self.name}
        for step in STEPS:
            if self.before_step is not None:
                self.before_step(step)
            self.heartbeat()
            t0 = _time.perf_counter()
            try:
                out = getattr(self, f"step_{step}")()
            finally:  # a rejecting gate raises: its time still belongs in the metrics
                self.seconds[step] = round(_time.perf_counter() - t0, 3)
            if out:
                metrics.update(out)
        metrics["seconds"] = self.seconds
        return metrics

    # ---- 1. labels ----------------------------------------------------------------------------
    def frames(self):
        items = self.store.candidates.frames(self.job.candidate_id, with_features=False)
        frames = self.store.frames([it.frame_id for it in items])
        return sorted(frames, key=lambda f: (f.time if f.time is not None else 0.0, f.id))

    def step_labels(self) -> dict:
        path = self.dir / "labels.json"
        if not path.exists():
            frames = [f for f in self.frames() if f.rgb and f.x]
            source = self.cfg.labels
            if source == "pseudo":
                got = pseudo_labels(frames, self.cfg.pseudo_threshold, self.cfg.pseudo_stable, self.cfg.pseudo_iou)
            elif source in ("gt", "import"):
                got = [ground_truth(f, "labels" if source == "gt" else "annotations") for f in frames]
            else:
                raise ModelError(f"job {self.job.id}: label source {source!r} cannot train a set")
            quality = pseudo_quality(frames, self.cfg.pseudo_stable, self.cfg.pseudo_iou) if source == "pseudo" else None
            rows = [{"frame": f.id, "time": f.time, "boxes": g[0], "labels": g[1], "predicted": f.predicted_scene}
                    for f, g in zip(frames, got) if g is not None]
            if len(rows) < 4:
                raise ModelError(f"job {self.job.id}: only {len(rows)} of {len(frames)} buffered frames have "
                                 f"{source} labels (need at least 4)")
            if not any(len(r["labels"]) for r in rows):  # nothing to learn, and a gate of 0 vs 0 mAP
                raise ModelError(f"job {self.job.id}: no {source} boxes in {len(rows)} buffered frames"
                                 + (f" (none scored >= {self.cfg.pseudo_threshold})" if source == "pseudo" else ""))
            _dump(path, {"source": source, "rows": rows, "pseudo_quality": quality})
        saved = _load(path)
        rows, quality = saved["rows"], saved.get("pseudo_quality")
        boxes = sum(len(r["labels"]) for r in rows)
        self.log(f"labels: {len(rows)} frames, {boxes} boxes ({self.cfg.labels})")
        out = {"labels": self.cfg.labels, "frames_labelled": len(rows), "boxes": boxes}
        if quality:  # the stream also carried ground truth: how good were the pseudo-labels?
            q = quality.get(f"{self.cfg.pseudo_threshold:g}")
            if q and q["precision"] is not None:
                self.log(f"labels: pseudo vs the stream's ground truth at {self.cfg.pseudo_threshold:g}: "
                         f"precision {q['precision']:.2f}, recall {q['recall']:.2f}")
            out["pseudo_quality"] = quality
        return out

    # ---- 2. cache -----------------------------------------------------------------------------
    def step_cache(self) -> dict:
        path = self.dir / "cache"
        rows = _load(self.dir / "labels.json")["rows"]
        if not (path / "cache.json").exists():
            FeatureCache.build(self.model, self.prepared(rows), progress=self.heartbeat).save(path)
        cache = FeatureCache.load(path)
        self.log(f"cache: {len(cache)} frames, {cache.nbytes() / 1e6:.1f} MB")
        return {"cache_mb": round(cache.nbytes() / 1e6, 2)}

    def prepared(self, rows: list[dict]):
        """The labelled buffered frames of ``rows`` as a PreparedSet (images from the store)."""
        by_id = {f.id: f for f in self.store.frames([r["frame"] for r in rows])}

        def samples():
            for r in rows:
                f = by_id[r["frame"]]
                yield Sample(f"frame{f.id}", self.store.get_image(f.rgb), self.store.get_image(f.x),
                             np.asarray(r["boxes"], np.float32).reshape(-1, 4),
                             np.asarray(r["labels"], np.int64), scene=self.name, image_id=f.id, time=f.time)

        return prepare_samples(samples(), len(rows), self.model.image_size, self.model.class_names,
                               progress=self.heartbeat)

    def _ranges(self, n: int) -> tuple[range, range, range, dict]:
        """(train, val, held) item ranges of a buffer of n frames in time order, and the split."""
        k = min(n - 1, max(1, round(n * self.cfg.holdout_fraction)))
        v, g = round(n * self.cfg.val_fraction), self.cfg.holdout_gap
        held = range(n - k, n)
        end = n - k - 2 * g - v  # train | gap | val | gap | held
        if v and end >= n / 3:
            return range(end), range(end + g, end + g + v), held, {"val_frames": v, "gap_frames": g}
        # too short for blocks and gaps (or val_fraction 0): early stopping on the gate's tail
        return range(n - k), held, held, {"val_frames": 0, "gap_frames": 0}

    @functools.cached_property
    def _splits(self) -> tuple[FeatureCache, FeatureCache, FeatureCache, dict]:
        cache = FeatureCache.load(self.dir / "cache")
        train, val, held, split = self._ranges(len(cache))
        return cache.subset(train), cache.subset(val), cache.subset(held), split

    @functools.cached_property
    def block_samples(self) -> tuple[object, object, object]:
        """(train, val, held) blocks as PreparedSets (for what trains on images, not the cache);
        read from the store once per run."""
        rows = _load(self.dir / "labels.json")["rows"]
        train, val, held, _ = self._ranges(len(rows))
        return tuple(self.prepared([rows[i] for i in part]) for part in (train, val, held))

    @functools.cached_property
    def _own_caches(self) -> dict[str, FeatureCache]:
        return {}

    def cache_for(self, name: str, block: str) -> FeatureCache:
        """The val or held block's cache as set ``name`` sees it: the shared cache, or for a set
        with its own X normalisation one built with its X maps (once per run)."""
        _, val, held, _ = self._splits
        base = val if block == "val" else held
        if name not in self.model.sets or not self.model.bank[name].has_xnorm:
            return base
        key = f"{name}/{block}"
        if key not in self._own_caches:
            _, vps, hps = self.block_samples
            self._own_caches[key] = base.with_x_set(self.model, vps if block == "val" else hps, name,
                                                    progress=self.heartbeat)
        return self._own_caches[key]

    def splits(self) -> tuple[FeatureCache, FeatureCache]:
        """(train, held): train on the earlier part of the buffer, gate on the latest (split by
        time); read once per run (train, classifier, monitor and gate steps share it)."""
        train, _, held, _ = self._splits
        return train, held

    def early_stopping(self) -> tuple[FeatureCache, dict]:
        """The block the set's best epoch is chosen on (the held-out tail for short buffers)."""
        _, val, _, split = self._splits
        return val, split

    # ---- 3. train -----------------------------------------------------------------------------
    def init_from(self) -> str:
        if self.refine:
            return self.refine
        how = self.cfg.init_from
        if how == "fallback":
            return self.fallback
        if how != "nearest":
            if how not in self.model.sets:
                raise ModelError(f"job {self.job.id}: init_from {how!r} is not a set of the bank ({', '.join(self.model.sets)})")
            return how
        rows = _load(self.dir / "labels.json")["rows"]
        votes = Counter(r["predicted"] for r in rows if r["predicted"] in self.model.sets)
        return votes.most_common(1)[0][0] if votes else self.fallback

    def step_train(self) -> dict:
        path = self.dir / SET_FILE
        result = self.dir / "train.json"
        if not result.exists():
            train, held = self.splits()
            val, split = self.early_stopping()
            init = self.init_from()
            cfg = get_preset(self.model.config.preset).fusion_train
            if self.cfg.epochs is not None:
                cfg.max_epochs = self.cfg.epochs
            cfg.seed, cfg.max_batches = self.cfg.seed, self.cfg.max_batches
            stop = (f"early stopping on {len(val)} frames between, {split['gap_frames']} frames apart" if split["val_frames"]
                    else "early stopping on the held-out frames" + (" (buffer too short for its own block)"
                                                                   if self.cfg.val_fraction else ""))
            extra = {}
            if self.cfg.module == "xnorm":
                init, m, extra = self._train_xnorm(init, len(held), stop)
            else:
                self.log(f"train: set {self.set_name} from {init} on {len(train)} frames, {len(held)} held out, {stop}")
                m = train_fusion_set(self.model, self.set_name, train, val, init_from=init, cfg=cfg,
                                     progress=self.heartbeat)
            save_set(self.model, self.set_name, path, {"scene": self.name, "parent": init, "job": self.job.id,
                                                       "module": self.cfg.module})
            _dump(result, {"init_from": init, "best_map50": m.get("best_map50"), "epochs": m.get("epochs"),
                           "train_frames": len(train), "held_frames": len(held), "module": self.cfg.module,
                           **extra, **split})
        elif self.set_name not in self.model.sets:
            add_set_file(self.model, path, name=self.set_name)
        r = _load(result)
        return {"init_from": r["init_from"], "train_frames": r["train_frames"], "held_frames": r["held_frames"],
                "epochs": r["epochs"], "module": r.get("module", "set"),
                **{k: r[k] for k in ("module_values", "module_kept") if k in r}}

    def _train_xnorm(self, init: str, held: int, stop: str) -> tuple[str, dict, dict]:
        """The X normalisation trained on the train block, then a set trained from ``init`` on
        the X maps it gives; the early-stopping block chooses between that set and a plain copy
        of the fallback, ``init`` or the unknown-scene set carrying the normalisation (the
        held-out tail stays the gate's)."""
        train_ps, val_ps, _ = self.block_samples
        cfg = self._xnorm_fit_cfg()
        self.log(f"train: X normalisation for {self.set_name} on {len(train_ps)} frames, {held} held out, {stop}")
        pairs, head, m = train_x_norm(self.model, train_ps, val_ps, cfg, progress=self.heartbeat, prior=self.cfg.xnorm_prior)
        states, scores = {}, {}

        def candidate(parent: str) -> None:  # the normalisation carried by a copy of ``parent``
            self.model.put_set(self.set_name, self._start_set(parent).with_xnorm(pairs, head), {"parent": parent},
                               replace=True)

        # every candidate carries the same normalisation, so one cache of its X maps serves them all
        rivals = [p for p in (init, self.fallback, self.unknown_set) if p in self.model.sets]
        for parent in dict.fromkeys(rivals + ([X_ONLY] if self.cfg.xnorm_x_only else [])):
            candidate(parent)
            scores[parent] = score_set_on_cache(self.model, self.set_name, self.cache_for(self.set_name, "val"))[0]
            states[parent] = self.model.bank[self.set_name]
        candidate(init)  # then a set trained on the normalised X maps, from init
        fcfg = get_preset(self.model.config.preset).fusion_train
        if self.cfg.epochs is not None:
            fcfg.max_epochs = self.cfg.epochs
        fcfg.seed, fcfg.max_batches = self.cfg.seed, self.cfg.max_batches
        own_train = self._splits[0].with_x_set(self.model, train_ps, self.set_name, progress=self.heartbeat)
        fm = train_fusion_set(self.model, self.set_name, own_train, self.cache_for(self.set_name, "val"), cfg=fcfg,
                              progress=self.heartbeat)
        scores["trained"] = fm["best_map50"]
        states["trained"] = self.model.bank[self.set_name]
        best = max(scores, key=scores.get)  # first wins a tie: a copy before the trained set
        parent, fs = (init if best == "trained" else best), states[best]
        self.model.put_set(self.set_name, fs, {"parent": parent}, replace=True)
        self.log(f"train: X and head normalisation ({fs.xnorm_values()} values) val X mAP@0.5 {m['best_map50']:.3f}; kept "
                 f"{'a set trained on it' if best == 'trained' else 'a copy of ' + best} (early-stopping block: "
                 + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()) + ")")
        return parent, fm if best == "trained" else m, {
            "module_values": fs.xnorm_values(), "module_val_map50": scores, "module_kept": best,
            "xnorm_fit": {k: m[k] for k in ("best_map50", "best_epoch", "epochs", "seconds", "prior")},
            "set_fit": {k: fm[k] for k in ("best_map50", "best_epoch", "epochs", "seconds")}}

    def _xnorm_fit_cfg(self):
        """The X normalisation's fit with early stopping (the gated fit, and the tail's choice of refit epochs)."""
        cfg = get_preset(self.model.config.preset).train
        cfg.max_epochs, cfg.patience, cfg.warmup_steps, cfg.seed = self.cfg.epochs or 20, self.cfg.xnorm_patience, 10, self.cfg.seed
        cfg.max_batches = self.cfg.max_batches
        return cfg

    def _start_set(self, parent: str):
        """The set a candidate copies: a bank set, or for X_ONLY a fresh x-passthrough set."""
        if parent == X_ONLY:
            return self.model.bank.new_set(cfg=dataclasses.replace(self.model.bank.cfg, conv_init="x-passthrough"))
        return self.model.bank[parent]

    # ---- 4. classifier ------------------------------------------------------------------------
    def replay(self) -> tuple[np.ndarray, list[str], np.ndarray, list[str]]:
        """Old scenes' features: (train pooled, train scenes, val pooled, val scenes), gathered
        once per run so the classifier and the monitor steps see the same replay even while the
        driving agent keeps adding to the reservoir.

        Base replay (from the models directory) + the agent's reservoir for training; base
        validation frames for the old-scene accuracy. Scenes added by earlier jobs that have no
        replay yet are represented by their own candidate's frames."""
        return self._replay

    @functools.cached_property
    def _replay(self) -> tuple[np.ndarray, list[str], np.ndarray, list[str]]:
        base = Replay.load(self.models_dir / REPLAY_FILE)
        tp, ts = [base.train_pooled], [base.scenes[i] for i in base.train_scene]
        vp, vs = [base.val_pooled], [base.scenes[i] for i in base.val_scene]
        known = set(self.model.scenes) - {self.name}
        res = [it for it in self.store.reservoir.items() if it.scene in known]
        if res:
            tp.append(np.stack([it.features for it in res]).astype(np.float32))
            ts += [it.scene for it in res]
        covered = set(ts)
        for e in self.store.bank.active(SET_KIND):
            cand = e.metrics.get("candidate")
            if e.name in known and e.name not in covered and cand is not None:
                feats = [it.features for it in self.store.candidates.frames(cand) if it.features is not None]
                if feats:
                    f = np.stack(feats).astype(np.float32)
                    cut = max(1, int(len(f) * 0.75))
                    tp.append(f[:cut]); ts += [e.name] * cut
                    vp.append(f[cut:]); vs += [e.name] * (len(f) - cut)
        return np.concatenate(tp), ts, np.concatenate(vp), vs

    def step_classifier(self) -> dict:
        path = self.dir / "classifier.safetensors"
        result = self.dir / "classifier.json"
        if not result.exists():
            train, held = self.splits()
            tp, ts, vp, vs = self.replay()
            old_val = [self.model.scenes.index(s) for s in vs]
            before = classifier_top1(self.model, vp, np.asarray(old_val))
            parent_scenes = [s for s in self.model.scenes if s != self.name or self.refine]
            if self.name not in self.model.scenes:
                self.model.grow_classifier(self.name)
            x = np.concatenate([tp, train.pooled().astype(np.float32)])
            y = ts + [self.name] * len(train)
            xv = np.concatenate([vp, held.pooled().astype(np.float32)])
            yv = vs + [self.name] * len(held)
            train_classifier(self.model, x, y, val_pooled=xv, val_labels=yv, progress=self.heartbeat)
            after = classifier_top1(self.model, vp, np.asarray(old_val))
            new_acc = classifier_top1(self.model, held.pooled().astype(np.float32),
                                      np.full(len(held), self.model.scenes.index(self.name)))
            save_classifier(self.model.classifier, path)
            _dump(result, {"old_before": before, "old_after": after, "new_held": new_acc,
                           "replay_frames": len(ts), "scenes": list(self.model.scenes),
                           "parent_scenes": parent_scenes})
        else:
            self.model.classifier = load_classifier(path, self.model.pooled_dim).to(self.model.device)
            self.model.set_trainable("none")
        r = _load(result)
        self.log(f"classifier: old-scene top-1 {r['old_before']:.3f} -> {r['old_after']:.3f}, "
                 f"new scene {r['new_held']:.3f} on held-out")
        return {"old_scene_cls_acc": {"before": r["old_before"], "after": r["old_after"]},
                "new_scene_cls_acc": r["new_held"], "replay_frames": r["replay_frames"]}

    # ---- 5. monitor ---------------------------------------------------------------------------
    @torch.no_grad()
    def _logits(self, pooled: np.ndarray) -> np.ndarray:
        t = torch.as_tensor(pooled, dtype=torch.float32, device=self.model.device)
        return self.model.classifier(t).float().cpu().numpy()

    def step_monitor(self) -> dict:
        if not (self.dir / "monitor.json").exists():
            train, held = self.splits()
            tp, ts, vp, vs = self.replay()
            x = np.concatenate([tp, train.pooled().astype(np.float32)])
            y = np.asarray([self.model.scenes.index(s) for s in ts + [self.name] * len(train)])
            xv = np.concatenate([vp, held.pooled().astype(np.float32)])
            base = load_base_monitor(self.models_dir)
            mon = NoveltyMonitor(base.config, info={"scenes": list(self.model.scenes), "job": self.job.id})
            mon.fit(logits=self._logits(x), features=x, labels=y)
            mon.calibrate(logits=self._logits(xv), features=xv)
            mon.save(self.dir, "monitor")
        mon = NoveltyMonitor.load(self.dir, "monitor")
        self.log(f"monitor: {mon.config.score} threshold {mon.threshold_:.4g} with {self.name} known")
        return {"monitor_threshold": float(mon.threshold_)}

    # ---- 6. gate ------------------------------------------------------------------------------
    def step_gate(self) -> dict:
        result = self.dir / "gate.json"
        if not result.exists():
            _, held = self.splits()
            level = self.cfg.gate_level
            draws = 0 if level is None else self.cfg.gate_draws

            def score(name: str):
                return score_set_on_cache(self.model, name, self.cache_for(name, "held"), draws, self.cfg.seed)

            has_unk = self.unknown_set not in (None, self.fallback) and self.unknown_set in self.model.sets
            cls = _load(self.dir / "classifier.json")
            scores = GateScores(
                new=score(self.set_name), fallback=score(self.fallback), fallback_name=self.fallback,
                cls_drop=cls["old_before"] - cls["old_after"],
                unknown=score(self.unknown_set) if has_unk else None, unknown_name=self.unknown_set if has_unk else None,
                current=score(self.refine) if self.refine else None, current_name=self.refine, draws=draws)
            rules = GateRules(level=level, margin=self.cfg.gate_margin, max_cls_drop=self.cfg.gate_max_cls_drop,
                              adopt_unknown_set=self.cfg.adopt_unknown_set, labels=self.cfg.labels)
            # written before the copy is made (its own file, ADOPTED_FILE), so a resumed job copies again
            _dump(result, decide(scores, rules).to_dict())
        g = _load(result)
        unk = g.get("map50_unknown_set")
        adopted = g.get("adopted", "trained")
        cur = g.get("map50_current")
        self.log(f"gate: new {g['map50_new']:.3f} vs fallback {g['map50_fallback']:.3f}"
                 + (f" and {g['unknown_set']} {unk:.3f}" if unk is not None else "")
                 + (f" and the current {self.refine} {cur:.3f}" if cur is not None else "") + ", classifier drop "
                 f"{g['cls_drop']:.3f} -> {'accepted' if g['accepted'] else 'rejected: ' + '; '.join(g['reasons'])}"
                 + (f" (keeps a copy of {adopted})" if g["accepted"] and adopted != "trained" else ""))
        out = {"gate": g}
        if not g["accepted"]:
            raise JobRejected(out)
        if adopted != "trained":
            self._adopt(adopted)
        return out

    def _adopt(self, source: str) -> None:
        """Write a copy of bank set ``source`` beside the trained set (once: a resumed job finds
        it there). The trained weights stay, so a job that must regrow its classifier after a
        conflict gates the same two sets again."""
        path = self.dir / ADOPTED_FILE
        meta = path.with_suffix(".json")
        if path.is_file() and meta.is_file() and _load(meta).get("meta", {}).get("copied_from") == source:
            return
        save_set(self.model, source, path, {"scene": self.name, "parent": source, "job": self.job.id,
                                            "copied_from": source}, as_name=self.name)

    # ---- 7. refit -----------------------------------------------------------------------------
    def step_refit(self) -> dict:
        """With ``JobConfig.refit``, an accepted X-normalisation module is trained again by the
        recipe the gate accepted (same start, each fit for its chosen number of epochs) on every
        buffered frame, the gate's tail included: the gate judged the recipe on frames it did not
        train on, and the bank gets it fitted on all of the scene's frames, as a model selection
        refits on all its data. Each fit keeps its last epoch (no frame is left to choose one on).
        Its own file, and the gated set stays in the model: a job regated after a classifier
        conflict scores the gated set, never the refit one."""
        g = _load(self.dir / "gate.json")
        if not (self.cfg.refit and self.cfg.module == "xnorm" and g.get("adopted", "trained") == "trained"):
            return {}
        result = self.dir / "refit.json"
        if not result.exists():
            t0 = _time.perf_counter()
            train = _load(self.dir / "train.json")
            gated, gated_meta = self.model.bank[self.set_name], self.model.bank.meta[self.set_name]
            every = self.prepared(_load(self.dir / "labels.json")["rows"])
            held = self.block_samples[2]
            epochs = train["xnorm_fit"]["best_epoch"] + 1
            chosen = None
            if self.cfg.refit_epochs == "tail":
                epochs = chosen = self._refit_epochs_on_tail()
            cfg = get_preset(self.model.config.preset).train
            cfg.max_epochs, cfg.patience, cfg.warmup_steps, cfg.seed = epochs, epochs, 10, self.cfg.seed
            cfg.max_batches, cfg.eval_every = self.cfg.max_batches, epochs  # fixed epochs: the last kept, scored once
            self.log(f"refit: X normalisation on all {len(every)} buffered frames for {epochs} epochs")
            pairs, head, m = train_x_norm(self.model, every, held, cfg, progress=self.heartbeat, prior=self.cfg.xnorm_prior)
            kept = train["module_kept"]
            parent = train["init_from"] if kept == "trained" else kept
            set_epochs = None
            try:
                self.model.put_set(self.set_name, self._start_set(parent).with_xnorm(pairs, head), {"parent": parent},
                                   replace=True)
                if kept == "trained":
                    fcfg = get_preset(self.model.config.preset).fusion_train
                    set_epochs = train["set_fit"]["best_epoch"] + 1
                    fcfg.max_epochs, fcfg.patience, fcfg.seed = set_epochs, set_epochs, self.cfg.seed
                    fcfg.max_batches, fcfg.eval_every = self.cfg.max_batches, set_epochs
                    own = FeatureCache.load(self.dir / "cache").with_x_set(self.model, every, self.set_name,
                                                                           progress=self.heartbeat)
                    own_held = own.subset(self._ranges(len(own))[2])  # scored once, the last epoch kept
                    train_fusion_set(self.model, self.set_name, own, own_held, cfg=fcfg, progress=self.heartbeat)
                save_set(self.model, self.set_name, self.dir / REFIT_FILE,
                         {"scene": self.name, "parent": parent, "job": self.job.id, "module": self.cfg.module, "refit": True})
            finally:
                self.model.put_set(self.set_name, gated, gated_meta, replace=True)
            _dump(result, {"frames": len(every), "xnorm_epochs": epochs, "set_epochs": set_epochs, "xnorm_prior": m["prior"],
                           "xnorm_epochs_on_tail": chosen,
                           "xnorm_map50_on_tail": m["best_map50"], "seconds": round(_time.perf_counter() - t0, 3)})
        r = _load(result)
        self.log(f"refit: on {r['frames']} frames in {r['seconds']:.0f} s")
        return {"refit": r}

    def _refit_epochs_on_tail(self) -> int:
        """JobConfig.refit_epochs "tail": the X normalisation fitted on every frame before the
        gate's tail (and its gap), early stopping on the tail; its best epoch, counted from 1."""
        rows = _load(self.dir / "labels.json")["rows"]
        held = self._ranges(len(rows))[2]
        before = self.prepared(rows[:max(1, held.start - self.cfg.holdout_gap)])
        _, _, m = train_x_norm(self.model, before, self.block_samples[2], self._xnorm_fit_cfg(), progress=self.heartbeat,
                              prior=self.cfg.xnorm_prior)
        self.log(f"refit: epochs chosen on the gate's {len(held)} frames after a fit on the {len(before)} before "
                 f"them: {m['best_epoch'] + 1} (X mAP@0.5 {m['best_map50']:.3f})")
        return m["best_epoch"] + 1

    # ---- 8. register --------------------------------------------------------------------------
    def step_register(self) -> dict:
        dest = self.store.bank.dir / f"{self.name}-job{self.job.id}"
        dest.mkdir(parents=True, exist_ok=True)
        mon = _load(self.dir / "monitor.json")
        g = _load(self.dir / "gate.json")
        adopted = g.get("adopted", "trained")  # gate.json of jobs gated before adoption existed
        refit = adopted == "trained" and (self.dir / "refit.json").is_file()
        kept = Path(ADOPTED_FILE if adopted != "trained" else REFIT_FILE if refit else SET_FILE)
        files = {SET_FILE: kept.name, "set.json": kept.with_suffix(".json").name,  # bank name: job file
                 "classifier.safetensors": "classifier.safetensors", "monitor.json": "monitor.json"}
        files[mon["arrays"]["file"]] = mon["arrays"]["file"]  # the monitor JSON names its arrays file
        for name, src in files.items():
            atomic_write(dest / name, lambda tmp, src=src: shutil.copyfile(self.dir / src, tmp))
        rel = lambda p: str(p.relative_to(self.store.root))  # noqa: E731
        graphs = {part: {"file": rel(path), "sha256": file_sha256(path)}
                  for part, path in self._export_graphs(dest).items()}
        train = _load(self.dir / "train.json")
        cls = _load(self.dir / "classifier.json")

        def grown_from_current(active: list[BankEntry]) -> None:
            others = [e for e in active if e.job_id != self.job.id]
            now = current_classifier_scenes(self.store, others, self.models_dir)
            if now != cls["parent_scenes"]:
                raise ClassifierConflict(
                    f"the bank's classifier changed while this job ran (now {now}, grown from "
                    f"{cls['parent_scenes']}): registering would drop a scene; regrow from the new one")

        entry = self.store.bank.register(
            self.name, dest / SET_FILE, parent=train["init_from"] if adopted == "trained" else adopted,
            kind=SET_KIND, scene=self.name, job_id=self.job.id, owner=self.owner, precondition=grown_from_current,
            metrics={"trained_as": self.name, "classifier_scenes": cls["scenes"], "adopted": adopted,
                     "map50_held": g.get("map50_adopted", g["map50_new"]), "map50_fallback_held": g["map50_fallback"],
                     "cls_drop": g["cls_drop"], "candidate": self.job.candidate_id, "refit": refit,
                     "classifier_file": rel(dest / "classifier.safetensors"),
                     "classifier_sha256": file_sha256(dest / "classifier.safetensors"),
                     "monitor_file": rel(dest / "monitor.json"), "monitor_sha256": file_sha256(dest / "monitor.json"),
                     **({"onnx": graphs} if graphs else {})})
        self.log(f"registered {entry.ref} in the bank")
        return {"bank_entry": entry.ref}

    def _export_graphs(self, dest: Path) -> dict[str, Path]:
        """The entry's ONNX graphs (set, own X and head normalisation, grown classifier) beside its weights
        and before the registry names them, when onnx is installed: an agent on ONNX Runtime loads
        them at its hot reload, and a crash leaves no entry without its graphs."""
        if importlib.util.find_spec("onnx") is None:
            return {}
        from detector.onnx_runtime import export_entry

        t0 = _time.perf_counter()
        model = copy.deepcopy(self.model).cpu()  # the job's model stays as it was; ONNX Runtime runs on the CPU
        add_set_file(model, dest / SET_FILE, name=self.name, replace=self.name in model.sets)
        model.classifier = load_classifier(dest / "classifier.safetensors", model.pooled_dim)
        with atomic_folder(dest / "onnx") as tmp:
            files = export_entry(model, self.name, tmp)
        self.log(f"register: {len(files)} ONNX graphs exported in {_time.perf_counter() - t0:.1f} s")
        return {part: dest / "onnx" / f for part, f in files.items()}


def run_claimed(store: Store, job: Job, owner: str, model: RGBXDetector, models_dir: Path,
                log: Callable[[str], None] | None = None, before_step: StepHook | None = None) -> str:
    """Run a job this owner holds; ends it done / rejected / failed. Returns the final status."""
    runner = AdaptationJob(store, job, owner, model, models_dir, log, before_step)
    try:
        metrics = runner.run()
    except ClassifierConflict as e:  # another job's classifier landed first: regrow on top of it
        for stale in ("classifier.json", "classifier.safetensors", "gate.json", "monitor*"):
            for p in runner.dir.glob(stale):
                p.unlink()
        status = store.jobs.fail(job.id, str(e), owner=owner, requeue=True)
        runner.log(f"classifier conflict -> {status}: {e}")
        return status
    except JobRejected as r:
        metrics = {**runner.metrics, "scene": runner.name, "seconds": runner.seconds, **r.args[0]}
        store.jobs.finish(job.id, "rejected", metrics, owner=owner)
        if runner.refine and job.candidate_id is not None:  # the buffer still backs the current version
            back_to_adapted(store, job.candidate_id, refine_rejected=job.id)
        runner.log("rejected" + (f": {runner.refine} keeps its current version" if runner.refine else ""))
        return "rejected"
    except Exception as e:  # noqa: BLE001 - any failure must end the job, visibly, and leave the bank alone
        msg = f"{type(e).__name__}: {e}"
        entry = next((b for b in store.bank.list(kind=SET_KIND) if b.job_id == job.id and b.status == "active"), None)
        if entry is not None:  # it failed after its one registry write: the bank already holds the result
            store.jobs.finish(job.id, "done", {"scene": runner.name, "seconds": runner.seconds, "bank_entry": entry.ref,
                                          "error_after_register": msg}, owner=owner)
            return "done"
        store.jobs.fail(job.id, msg, owner=owner)
        runner.log(f"failed: {msg}")
        return "failed"
    store.jobs.finish(job.id, "done", metrics, owner=owner)
    if job.candidate_id is not None:  # the buffer has become a bank entry: say so in `memory stats`
        back_to_adapted(store, job.candidate_id, job=job.id, set=runner.name)
    return "done"
