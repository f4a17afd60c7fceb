"""The learning curve's `job` row: the product's adaptation job on the exposure's buffer, and the
bank it leaves, scored on every scene.

The other rows force a module on every hidden-scene still. What a car gets is a bank: the job
(adapt.job.run with the plan's JobConfig, ground-truth labels) trains the module, keeps it or a
copy on its early-stopping block, grows the classifier, refits the monitor and passes its gate or
not; the bank then routes each still by its grown classifier. The buffer goes into the store drive
after drive, so the job's held-out tail (the gate's frames) is the last drives' streets, not
neighbours of the frames it trained on. Scored on the split's stills of every scene: the adapted
bank in mode adaptive, paired with the stack it started from (adaptive on each scene; also the
fallback and x-adapter on the hidden one), and the old scenes' classifier top-1 before and after.
"""
from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable

from adapt.agent.runtime import Agent
from adapt.study.stages import agent_config
from detector.data import prepare
from detector.evaluate import evaluate, paired_gain
from detector.fusion import count_parameters
from scenarios.errors import DataError

ROUTED = "adaptive"


def _known_top1(ev: dict, known: list[str]) -> float | None:
    """Classifier top-1 over the known scenes' stills (each scene weighted by its stills)."""
    top, images = ev.get("classifier_top1") or {}, ev["images"]
    have = [s for s in known if top.get(s) is not None]
    n = sum(images[s] for s in have)
    return round(sum(top[s] * images[s] for s in have) / n, 4) if n else None


def job_row(base, models_dir: Path, world, plan, scene: str, samples: list, split: str,
            log: Callable[[str], None] = print) -> dict:
    """Run the job on ``samples`` (``buffered_samples``' pairs, ground truth) in a scratch store
    beside a fresh agent of ``models_dir`` (the stack ``base`` was loaded from); the row's fields.

    The buffer reaches the job as the agent's own: its frames logged with the classifier's scene
    and probabilities, the candidate closed and split by ``Agent._enqueue`` (one job per
    condition it finds), each job run inline. Both banks are scored at the agent's routing
    confidence. Unlike a drive: no known-scene frames reach the reservoir, so the classifier's
    replay is the stack's own."""
    fallback = base.config.fallback
    cfg = agent_config(plan, "gt")
    conf = cfg.min_confidence
    all_ps = prepare(world, world.indices(split=split), base.image_size)
    ref = evaluate(base, world, modes=[ROUTED, fallback, "x-adapter"], prepared=all_ps, min_confidence=conf)
    tmp = Path(tempfile.mkdtemp(prefix="rgbx-expo-job-"))
    try:
        with Agent(models_dir, tmp / "agent", cfg, adapt="inline", device="cpu", log=log) as agent:
            store = agent.store
            frames = [s for _, s in samples]
            cand = store.candidates.open(frames[0].time, capacity=len(frames))
            scenes = list(agent.model.scenes)  # the stack's: no job runs before the buffer is whole
            for s in frames:
                probs, pooled, _st, set_name, det = agent._infer(s)
                fid = store.log_frame(s.drive, s.frame_index, s.time, scenes[int(probs.argmax())],
                                      {k: float(v) for k, v in zip(scenes, probs)}, 0.0, True, set_name,
                                      rgb=s.rgb, x=s.x, features={"pooled": pooled},
                                      detections={"boxes": det.boxes, "scores": det.scores, "classes": det.classes},
                                      labels={"boxes": s.boxes, "labels": s.labels}, true_scene=s.scene)
                store.candidates.add(cand, fid, s.time, pooled)
            t = time.perf_counter()
            ids = agent._enqueue(cand)
            job_s = time.perf_counter() - t
            jobs = [store.jobs.get(j) for j in ids]
            after = evaluate(agent.model, world, modes=[ROUTED], prepared=all_ps, min_confidence=conf)
            bank = list(agent.model.sets)
            names = [(j.metrics or {}).get("scene") for j in jobs]
            params = [count_parameters(agent.model.bank[n]) + agent.model.bank[n].xnorm_values()
                      for n in names if n in agent.model.sets]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if not jobs:
        raise DataError(f"the buffer of {len(samples)} frames queued no job (too few frames for the plan's trigger?)")
    known = [s for s in ref["scenes"] if s != scene]

    def job_info(job) -> dict:
        metrics = job.metrics or {}
        gate = metrics.get("gate") or {}
        return {"id": job.id, "status": job.status, "error": job.error, "kept": metrics.get("module_kept", "trained"),
                "adopted": gate.get("adopted", "trained" if gate.get("accepted") else None),
                "accepted": gate.get("accepted"), "reasons": gate.get("reasons"),
                "old_scene_cls_acc": metrics.get("old_scene_cls_acc"), "train_frames": metrics.get("train_frames"),
                "held_frames": metrics.get("held_frames"), "seconds_by_step": metrics.get("seconds")}

    infos = [job_info(j) for j in jobs]
    lead = next((i for i in infos if i["accepted"]), infos[0])  # the row speaks for an accepted job if any
    return {"mode": f"{ROUTED} (the adapted bank, routed by its classifier at {conf})", "min_confidence": conf,
            "map50": round(after["map50"][ROUTED][scene], 4), "ci95": after["ci95_map50"][ROUTED][scene],
            "vs_fallback": paired_gain(after, ROUTED, ref, fallback, scene),
            "vs_x_adapter": paired_gain(after, ROUTED, ref, "x-adapter", scene),
            "vs_before": paired_gain(after, ROUTED, ref, ROUTED, scene),
            "known": {s: paired_gain(after, ROUTED, ref, ROUTED, s) for s in known},
            "known_map50_before": {s: round(ref["map50"][ROUTED][s], 4) for s in known},
            "old_scene_top1": {"before": _known_top1(ref, known), "after": _known_top1(after, known)},
            "routing": after["routing"].get(ROUTED, {}).get(scene),
            "routing_before": ref["routing"].get(ROUTED, {}).get(scene),
            "job": {**lead, "seconds": round(job_s, 1), "bank": bank, "jobs": len(infos),
                    "accepted_jobs": sum(bool(i["accepted"]) for i in infos)},
            "jobs": infos, "params": sum(params) if params else None, "x_alone": None, "rgb_alone": None}
