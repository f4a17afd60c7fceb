"""Atomic file and folder writes for the detector and adapt layers: scenarios.files, the one
home of write-to-temp-then-rename, under the name these layers have always imported."""
from scenarios.files import atomic_folder, atomic_write, write_json

__all__ = ["atomic_folder", "atomic_write", "write_json"]
