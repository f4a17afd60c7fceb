"""Background frame logging, so the drive loop does not wait for PNG encoding and fsync.

Why: logging a frame with images costs milliseconds (PNG encode, fsync, commit), most of it
waiting on the disk; done on the loop's thread that time is added to every frame. A
``BackgroundLogger`` moves it to one writer thread behind a bounded queue: ``submit`` copies the
arrays and returns a ``Future`` that resolves to the frame id once the row is committed (the same
promise as ``Store.log_frame``). Frames still queued when the process is killed are lost; a
resolved future's frame is on disk. The queue bound keeps memory flat if the disk falls behind
(``submit`` then blocks, which is the honest back-pressure).
"""
from __future__ import annotations

import queue
import threading
from concurrent.futures import Future
from typing import Any

import numpy as np

from memory.errors import StoreError

_STOP = object()


class BackgroundLogger:
    """One writer thread feeding ``store.log_frame`` (+ reservoir offer / candidate add).

    Use as a context manager, or call ``close()``; ``flush()`` waits for everything submitted.
    The first error of the writer is raised again by the next ``submit``/``flush``/``close``.
    """

    def __init__(self, store, max_pending: int = 64):
        self.store = store
        self._q: queue.Queue = queue.Queue(maxsize=max_pending)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="rgbx-store-logger", daemon=True)
        self._thread.start()

    def submit(self, *args: Any, reservoir: tuple[str, np.ndarray] | None = None,
               candidate: tuple[int, float, np.ndarray | None] | None = None,
               **kwargs: Any) -> Future:
        """Queue ``store.log_frame(*args, reservoir=reservoir, **kwargs)`` (the offer in the row's
        transaction); then, with the new frame id, ``store.candidates.add(cand_id, id, time,
        features)`` when given. Returns a Future of the frame id."""
        self._raise()
        fut: Future = Future()
        copy = {k: (np.array(v, copy=True) if isinstance(v, np.ndarray) else v)
                for k, v in kwargs.items()}
        if isinstance(copy.get("features"), dict):
            copy["features"] = {n: np.array(a, copy=True) for n, a in copy["features"].items()}
        self._q.put((fut, args, copy, reservoir, candidate))
        return fut

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is _STOP:
                self._q.task_done()
                return
            fut, args, kwargs, reservoir, candidate = item
            try:
                if self._error is not None:
                    raise StoreError(f"background logger stopped after an error: {self._error}")
                fid = self.store.log_frame(*args, **kwargs, reservoir=reservoir)
                if candidate is not None:
                    self.store.candidates.add(candidate[0], fid, candidate[1], candidate[2])
                fut.set_result(fid)
            except BaseException as e:  # noqa: BLE001 - handed to the caller via _raise
                if self._error is None:
                    self._error = e
                fut.set_exception(e)
            finally:
                self._q.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def flush(self) -> None:
        """Wait until every submitted frame is committed (or failed)."""
        self._q.join()
        self._raise()

    def close(self) -> None:
        if self._thread.is_alive():
            self._q.put(_STOP)
            self._thread.join()
        self._raise()

    def __enter__(self) -> "BackgroundLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
