"""The driving agent: per frame, one RGB backbone pass feeds the classifier, the novelty monitor
and the detector; unknown frames use the fallback set and are buffered; a full buffer becomes an
adaptation job; new bank entries are picked up between frames (hot reload)."""
from __future__ import annotations

import copy
import os
import socket
import time as _time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from adapt.bank_files import SET_KIND, BankSync
from adapt.novelty.base_fit import load_base_monitor
from adapt.agent.conditions import find_conditions
from adapt.config import ADAPT_MODES, RUNTIMES, AgentConfig
from adapt.agent.sources import Source
from adapt.job.params import JOB_KIND, JobParams, enqueue
from detector.checkpoint import load_models
from detector.data import prepare_frame, to_unit
from detector.errors import ModelError
from detector.model import Features, resolve_device
from memory.errors import StoreError
from memory.store import Store
from scenarios.sample import Sample



@dataclass
class FrameResult:
    """What the agent did with one frame."""

    frame_id: int
    index: int | None
    time: float
    scene: str | None
    confidence: float
    novelty: float
    smoothed: float
    state: str
    event: str | None
    set_name: str
    detections: int
    candidate: int | None
    jobs: list[int] = field(default_factory=list)


def _fresh(c) -> int:
    """Frames buffered since the candidate (re)opened: a reopened one already holds its scene's."""
    return c.seen - int(c.info["seen_at_reopen"]) if c.info.get("refine") else c.count


def owner_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


class Agent:
    """One agent = a base models directory + an agent directory (its replay store and bank)."""

    def __init__(self, models_dir: str | Path, agent_dir: str | Path, config: AgentConfig | None = None,
                 adapt: str = "inline", device: str = "auto", log: Callable[[str], None] | None = None,
                 before_step: Callable[[str], None] | None = None, runtime: str = "torch"):
        if adapt not in ADAPT_MODES:
            raise ValueError(f"unknown adapt mode {adapt!r}; choose from {', '.join(ADAPT_MODES)}")
        if runtime not in RUNTIMES:
            raise ModelError(f"unknown runtime {runtime!r}; choose from {', '.join(RUNTIMES)}")
        self.models_dir = Path(models_dir).resolve()
        self.device = resolve_device(device)
        self.model = load_models(self.models_dir, self.device)  # validates before the store is touched
        self.model.eval()
        base_monitor = load_base_monitor(self.models_dir)
        if self.model.config.fallback not in self.model.sets:
            raise ModelError(f"{self.models_dir}: fallback set {self.model.config.fallback!r} missing from the bank")
        if config is not None:
            self._check_fallback(config)  # before the store is created
        if runtime == "onnx" and self.device.type != "cpu":
            raise ModelError("the onnx runtime runs on the CPU (give --device cpu)")
        self.store = Store.open(agent_dir, create=True)
        self._checkpoints, self._onnx_dir = None, None
        try:  # whatever fails from here closes what is open: the store, its checkpoint thread, the export
            self._checkpoints = self.store.checkpointer()  # no frame's commit pays for a checkpoint
            self._start(config, base_monitor, adapt, log, before_step, runtime)
        except BaseException:
            self.close()
            raise

    def _start(self, config: AgentConfig | None, base_monitor, adapt: str, log, before_step, runtime: str) -> None:
        if config is None:
            config = AgentConfig.saved_in(self.store) or AgentConfig()
            self._check_fallback(config)
        self.model.config.fallback = config.fallback  # unsure frames route to the same set as unknown ones
        config.save_in(self.store)
        self.store.meta_set("class_names", list(self.model.class_names))
        self.store.meta_set("models_dir", str(self.models_dir))
        self.config = config
        self.adapt = adapt
        self.before_step = before_step  # inline jobs call it with each step's name (tests inject crashes)
        self.log = log or (lambda line: None)
        self.bank = BankSync(self.model, base_monitor)
        self.bank.sync(self.store, force=True)
        self._bad_bank_version: int | None = None
        self.runtime, self.onnx = runtime, None
        self._onnx_state: tuple[dict, str | None] = ({}, None)  # (set refs, classifier ref) the sessions run
        if runtime == "onnx":
            self._export_onnx()
        self._new_stream()

    def _export_onnx(self) -> None:
        """The bank's networks as ONNX graphs for the frame loop; jobs still train on the eager
        model. The whole stack is exported once, into a temp folder of this process's own; after
        a bank change the new entries' own graphs (written by their jobs) are loaded, and the
        stack is exported again only when an entry has none (onnx missing when its job ran)."""
        import tempfile

        from detector.files import atomic_folder
        from detector.onnx_runtime import OnnxDetector, export

        t0 = _time.perf_counter()
        if self.onnx is not None and self._load_entry_graphs():
            self.log(f"onnx runtime: the new bank entries' graphs loaded in {_time.perf_counter() - t0:.1f} s")
            return
        if self._onnx_dir is None:
            self._onnx_dir = Path(tempfile.mkdtemp(prefix="rgbx-agent-onnx-")) / "graphs"
        with atomic_folder(self._onnx_dir) as tmp:
            export(self.model, tmp, self.models_dir)
        self.onnx = OnnxDetector(self.model, self._onnx_dir, threads=torch.get_num_threads())
        self._onnx_state = (dict(self.bank.state.sets), self.bank.state.classifier_ref)
        self.log(f"onnx runtime: {len(self.onnx.sessions)} graphs exported in {_time.perf_counter() - t0:.1f} s")

    def _load_entry_graphs(self) -> bool:
        """Bring the ONNX sessions in step with the bank from the entries' own graphs; False
        (nothing changed) when a changed set or classifier has none."""
        sets, cls_ref = self.bank.state.sets, self.bank.state.classifier_ref
        loaded, loaded_cls = self._onnx_state
        entries = {e.ref: e for e in self.store.bank.active(SET_KIND)}
        changed = [ref for name, ref in sets.items() if loaded.get(name) != ref]
        if cls_ref != loaded_cls and cls_ref not in changed:
            return False  # the classifier went back to an older entry's or the base's
        if any("onnx" not in getattr(entries.get(ref), "metrics", {}) for ref in changed):
            return False
        for name in [n for n in loaded if n not in sets]:
            self.onnx.drop_set(name)
        for name, ref in sets.items():
            if ref in changed:
                graphs = entries[ref].metrics["onnx"]
                parts = {p: g for p, g in graphs.items() if p != "classifier" or ref == cls_ref}
                self.onnx.load_entry(name, {p: self.store.root / g["file"] for p, g in parts.items()},
                                     {p: g["sha256"] for p, g in parts.items()})
        self._onnx_state = (dict(sets), cls_ref)
        return True

    def _check_fallback(self, config: AgentConfig) -> None:
        for what, name in (("fallback", config.fallback), ("unknown-scene", config.unknown_set)):
            if name is not None and name not in self.model.sets:
                raise ModelError(f"{self.models_dir}: {what} set {name!r} is not in the bank "
                                 f"({', '.join(self.model.sets)})")

    # ---- state --------------------------------------------------------------------------------
    @property
    def monitor(self):
        return self.bank.monitor

    def _new_stream(self) -> None:
        self.tracker = self.monitor.hysteresis()
        self.recent: deque = deque(maxlen=max(self.tracker.config.n, 1) + 1)
        self.candidate: int | None = None
        self.candidate_queued = False

    def reload(self) -> bool:
        """Pick up bank changes (another process's job, a retire); resets the novelty tracker
        when the monitor changed, since its threshold and known scenes did."""
        before = self.bank.state.classifier_ref
        version = self.store.bank.version()
        if version == self._bad_bank_version:
            return False
        try:
            changed = self.bank.sync(self.store, version=version)
        except (StoreError, ModelError) as e:  # a broken entry must not stop the driving loop
            self._bad_bank_version = version
            self.log(f"bank version {version} not loaded, driving on with the current bank: {e}")
            return False
        if changed and self.runtime == "onnx":
            self._export_onnx()
        if changed and self.bank.state.classifier_ref != before:
            self.log(f"bank reloaded: sets {', '.join(self.model.sets)}; classifier knows {', '.join(self.model.scenes)}")
            self.end_stream()  # an open candidate was judged by the old monitor: queue or discard it now
            self._new_stream()
        return changed

    # ---- one frame ----------------------------------------------------------------------------
    @torch.no_grad()
    def _infer(self, s: Sample):
        m = self.model
        rgb, x, scale = prepare_frame(s, m.image_size, m.class_names)
        r, t = m.inputs(to_unit(rgb).to(self.device), to_unit(x).to(self.device))
        if self.onnx is not None:  # the session's float32 arrays go to the monitor as they are
            rgb_maps, pooled_np, logits_np = self.onnx.frame(r.numpy())
            logits = torch.from_numpy(logits_np)
        else:
            rb = m.backbone("rgb", r)
            pooled = m.pool(rb, r)
            logits = m.classifier(pooled)
            pooled_np, logits_np = pooled.float().cpu().numpy(), logits.float().cpu().numpy()
        probs = torch.softmax(logits, dim=1)
        score = float(self.monitor.score(logits=logits_np, features=pooled_np)[0])
        status = self.tracker.step(score)
        if status.state == "unknown":
            set_name = self.config.unknown_route
        else:
            set_name = m.route(probs, "adaptive", self.config.min_confidence)[0]
        scale = torch.as_tensor([1.0 / scale], device=self.device)
        if self.onnx is not None:
            det = m.decode(*self.onnx.fused_outputs(rgb_maps, t.numpy(), [set_name]), img_scale=scale)[0]
        else:
            feats = Features(m.bifpn("rgb", rb), m.x_maps(t, [set_name]), pooled)
            det = m.decode(*m.head_outputs(m.fuse(feats, [set_name]), [set_name]), img_scale=scale)[0]
        return probs[0].cpu().numpy(), pooled_np[0], status, set_name, det

    def step(self, s: Sample) -> FrameResult:
        self.reload()
        probs, pooled, st, set_name, det = self._infer(s)
        scenes = list(self.model.scenes)
        top = int(probs.argmax()) if len(scenes) else 0
        scene = scenes[top] if scenes else None
        conf = float(probs[top]) if scenes else 0.0
        t = float(s.time if s.time is not None else (s.frame_index or 0))
        unknown = st.state == "unknown"
        keep_images = unknown or st.over
        # an over-threshold frame while known keeps its images in memory: most such stretches
        # never turn unknown, and a new stream (also after a crash) starts without them anyway
        pending = s if keep_images and not unknown else None
        labels = ({"boxes": np.asarray(s.boxes), "labels": np.asarray(s.labels)} if s.labelled else None)
        replay = not unknown and not st.over and scene is not None and conf >= self.config.min_confidence
        fid = self.store.log_frame(
            s.drive, s.frame_index, t, scene, dict(zip(scenes, probs.tolist())), st.raw, unknown, set_name,
            rgb=s.rgb if unknown else None, x=s.x if unknown else None,
            features={"pooled": pooled} if unknown else None,
            detections={"boxes": det.boxes, "scores": det.scores, "classes": det.classes},
            labels=labels, true_scene=s.scene, reservoir=(scene, pooled) if replay else None)
        self.recent.append((st.index, fid, t, pooled, keep_images, scene, pending))
        jobs = self._buffer(st, fid, t, pooled)
        return FrameResult(fid, s.frame_index, t, scene, conf, st.raw, st.smoothed, st.state, st.event, set_name,
                           len(det), self.candidate, jobs)

    # ---- candidates and jobs ------------------------------------------------------------------
    def _buffer(self, st, fid: int, t: float, pooled: np.ndarray) -> list[int]:
        jobs: list[int] = []
        if st.event == "enter":
            onset = st.onset if st.onset is not None else st.index
            first = [r for r in self.recent if r[0] >= onset and r[4]]
            # who the classifier says the stretch is: its first frames and the few before its onset
            target = self._refine_target([r[5] for r in self.recent]) if self.config.refine else None
            if target is not None:
                self.candidate, scene = target
                self.store.candidates.reopen(self.candidate, {"refine": scene})
                self.log(f"frame {st.index}: unknown frames the classifier calls {scene}; candidate "
                         f"{self.candidate}, which made it, reopened to refine it")
            else:
                self.candidate = self.store.candidates.open(first[0][2] if first else t)
                self.log(f"frame {st.index}: entered an unknown scene; candidate {self.candidate} opened")
            self.candidate_queued = False
            self._keep_pending(onset)
            for _, f, tt, p, _, _, _ in first:
                self.store.candidates.add(self.candidate, f, tt, p)
        elif st.state == "unknown" and self.candidate is not None and not self.candidate_queued:
            self.store.candidates.add(self.candidate, fid, t, pooled)
        if self.candidate is not None and not self.candidate_queued:
            c = self.store.candidates.get(self.candidate)
            fresh = _fresh(c)
            full = fresh >= self.config.trigger_frames and c.span >= self.config.min_span_s
            ended = st.event == "exit"
            if full or (ended and fresh >= self.config.min_frames and c.span >= self.config.min_span_s):
                self.candidate_queued = True  # before an inline job's reload looks at it
                jobs = self._enqueue(self.candidate)
            elif ended:
                self._too_few(c, f"frame {st.index}: left the unknown scene")
        if st.event == "exit":
            self.candidate, self.candidate_queued = None, False
        return jobs

    def _keep_pending(self, onset: int) -> None:
        """Store the images of the frames from ``onset`` that waited in memory (logged while
        known, over threshold), so every buffered frame has its images as it had before."""
        for k, r in list(enumerate(self.recent)):
            if r[0] >= onset and r[6] is not None:
                self.store.keep_images(r[1], r[6].rgb, r[6].x, {"pooled": r[3]})
                self.recent[k] = r[:6] + (None,)

    def end_stream(self) -> list[int]:
        """The stream ended while unknown: judge the open candidate as if the scene was left
        (the next stream starts a fresh tracker, so an open candidate would be orphaned)."""
        cand, self.candidate = self.candidate, None
        queued, self.candidate_queued = self.candidate_queued, False
        if cand is None or queued:
            return []
        c = self.store.candidates.get(cand)
        if _fresh(c) >= self.config.min_frames and c.span >= self.config.min_span_s:
            return self._enqueue(cand)
        self._too_few(c, "stream ended")
        return []

    def _too_few(self, c, when: str) -> None:
        """A stretch ended with too few frames: a new candidate is discarded, a reopened one goes
        back to backing its scene (its new frames stay, for the next refinement)."""
        if c.info.get("refine"):
            from adapt.job.run import back_to_adapted

            back_to_adapted(self.store, c.id)
            self.log(f"{when}; candidate {c.id} back to adapted ({_fresh(c)} new frames, too few to refine)")
        else:
            self.store.candidates.close(c.id, "discarded", {"reason": f"only {c.count} frames"})
            self.log(f"{when}; candidate {c.id} discarded ({c.count} frames)")

    def _refine_target(self, predicted: list[str | None]) -> tuple[int, str] | None:
        """(candidate, scene) when most of ``predicted`` (the scenes the classifier gave the frames
        around an unknown stretch's onset) is a scene a job made from that (adapted) candidate."""
        votes = Counter(p for p in predicted if p is not None).most_common(1)
        if not votes or 2 * votes[0][1] <= len(predicted):
            return None
        scene = votes[0][0]
        for e in self.store.bank.active(SET_KIND):
            cand = e.metrics.get("candidate")
            if e.name == scene and cand is not None and self.store.candidates.get(cand).status == "adapted":
                return int(cand), scene
        return None

    def _enqueue(self, cand_id: int) -> list[int]:
        """Close the candidate and enqueue one job per condition it holds (GMM split)."""
        items = self.store.candidates.frames(cand_id)
        refine = self.store.candidates.get(cand_id).info.get("refine")
        params = JobParams.of(self.config, refine=refine)
        split = None
        if not refine:  # a refinement is one scene by construction: its next version trains on the whole buffer
            feats = np.stack([it.features for it in items]).astype(np.float32)
            times = np.asarray([it.time for it in items])
            drives = [f.drive for f in self.store.frames([it.frame_id for it in items])]
            # the monitor's metric separates scenes; raw pooled features split by street
            embedded = self.monitor.embed(feats)
            split = find_conditions(feats if embedded is None else embedded, times, streams=drives,
                                    normalize=embedded is None, max_clusters=self.config.max_clusters,
                                    min_size=self.config.min_frames, seed=self.config.job.seed)
        groups = [cand_id]
        if split is not None and split.n_conditions > 1:
            # the store has no "split" status: the parent is closed and names its children
            self.store.candidates.close(cand_id, "closed", {"split": split.n_conditions, "reason": split.reason})
            groups = []
            for k in range(split.n_conditions):
                mine = [it for it, lab in zip(items, split.labels) if lab == k]
                cid = self.store.candidates.open(mine[0].time, info={"parent": cand_id, "condition": k})
                for it in mine:
                    self.store.candidates.add(cid, it.frame_id, it.time, it.features)
                groups.append(cid)
        jobs = []
        for cid in groups:
            if self.config.job.labels == "none":  # buffer only: export, label, import, then `rgbx jobs`
                self.store.candidates.close(cid, "closed", {"awaiting": "labels"})
                self.log(f"candidate {cid}: {self.store.candidates.get(cid).count} frames buffered for labelling")
                continue
            if self.adapt == "off":  # monitor only: keep the buffer, never queue training
                self.store.candidates.close(cid, "closed", {"awaiting": "adapt off"})
                self.log(f"candidate {cid}: {self.store.candidates.get(cid).count} frames buffered (adaptation off)")
                continue
            self.store.candidates.close(cid, "queued")
            jid = enqueue(self.store, cid, params)
            jobs.append(jid)
            self.log(f"candidate {cid}: {self.store.candidates.get(cid).count} frames buffered; adaptation job {jid} queued"
                     + (f" (refines {refine})" if refine else ""))
        if self.adapt == "inline":
            for jid in jobs:
                self.run_job_inline(jid)
        return jobs

    def run_job_inline(self, job_id: int) -> None:
        from adapt.job.run import run_claimed

        job = self.store.jobs.claim(owner_name(), kinds=[JOB_KIND])
        if job is None:
            return
        run_claimed(self.store, job, owner_name(), copy.deepcopy(self.model), self.models_dir, log=self.log,
                    before_step=self.before_step)
        self.reload()

    # ---- a whole stream -----------------------------------------------------------------------
    def run(self, source: Source, on_frame: Callable[[FrameResult], None] | None = None,
            max_frames: int | None = None) -> dict:
        """Stream a source through the agent; returns the summary (also for the CLI's --json)."""
        self._new_stream()
        started = _time.perf_counter()
        n = flagged = 0
        for s in source.frames:
            r = self.step(s)
            n += 1
            flagged += r.state == "unknown"
            if on_frame is not None:
                on_frame(r)
            if max_frames is not None and n >= max_frames:
                break
        self.end_stream()
        seconds = _time.perf_counter() - started
        return self.summary(n, flagged, seconds)

    def summary(self, frames: int, flagged: int, seconds: float) -> dict:
        jobs = [{"id": j.id, "status": j.status, "candidate": j.candidate_id,
                 "scene": (j.metrics or {}).get("scene"), "error": j.error} for j in self.store.jobs.list()]
        return {"frames": frames, "flagged": flagged, "seconds": round(seconds, 3),
                "fps": round(frames / seconds, 2) if seconds > 0 else None,
                "candidates": [{"id": c.id, "status": c.status, "count": c.count, "span": round(c.span, 3)}
                               for c in self.store.candidates.list()],
                "jobs": jobs, "bank": list(self.model.sets), "scenes": list(self.model.scenes)}

    def close(self) -> None:
        if self._checkpoints is not None:
            self._checkpoints.close()
        self.store.close()
        if self._onnx_dir is not None:
            import shutil

            shutil.rmtree(self._onnx_dir.parent, ignore_errors=True)

    def __enter__(self) -> "Agent":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
