"""The replay store: SQLite frames log, blobs, reservoir, candidate buffer, job queue, bank registry.

Knows nothing of the agent or the models: it stores arrays, bytes and JSON. Start at
``memory.store.Store``.
"""
from memory.errors import StoreError
from memory.store import (SCHEMA_VERSION, BankEntry, Candidate, CandidateItem, Frame, Job,
                          ReservoirItem, Store, StoreConfig)

__all__ = ["Store", "StoreConfig", "StoreError", "Frame", "Job", "BankEntry", "Candidate",
           "CandidateItem", "ReservoirItem", "SCHEMA_VERSION"]
