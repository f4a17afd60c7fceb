"""A worker process: claims adaptation jobs from an agent's store and runs them, so the driving
loop never waits for training. Crashed workers' jobs come back when their lease expires."""
from __future__ import annotations

import copy
import time as _time
from pathlib import Path
from typing import Callable

from adapt.agent.runtime import JOB_KIND, owner_name
from adapt.bank_files import BankSync
from adapt.novelty.base_fit import load_base_monitor
from adapt.job.run import run_claimed
from detector.checkpoint import load_models
from detector.errors import ModelError
from detector.model import resolve_device
from memory.store import Store


def work(agent_dir: str | Path, models_dir: str | Path | None = None, device: str = "auto", once: bool = False,
         poll_s: float = 2.0, max_jobs: int | None = None, log: Callable[[str], None] | None = None,
         before_step: Callable[[str], None] | None = None) -> list[dict]:
    """Run jobs until stopped (``once``: until the queue is empty). Returns [{id, status}].
    ``before_step`` sees each job step's name before it runs (tests inject crashes there)."""
    log = log or (lambda line: None)
    store = Store.open(agent_dir, create=False)
    try:
        models_dir = models_dir or store.meta_get("models_dir")
        if not models_dir:
            raise ModelError(f"{agent_dir}: the store does not name its models directory; pass --models")
        model = load_models(models_dir, resolve_device(device))
        model.eval()
        bank = BankSync(model, load_base_monitor(models_dir))
        owner = owner_name()
        ran: list[dict] = []
        while max_jobs is None or len(ran) < max_jobs:
            for jid, status in store.jobs.requeue_expired():
                log(f"job {jid}: lease expired -> {status}")
            job = store.jobs.claim(owner, kinds=[JOB_KIND])
            if job is None:
                if once:
                    break
                _time.sleep(poll_s)
                continue
            log(f"job {job.id}: claimed (attempt {job.attempts})")
            bank.sync(store)
            status = run_claimed(store, job, owner, copy.deepcopy(model), Path(models_dir), log, before_step)
            log(f"job {job.id}: {status}")
            ran.append({"id": job.id, "status": status})
        return ran
    finally:
        store.close()
