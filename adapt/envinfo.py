"""What a result was computed on: package versions, CPU, thread settings (`rgbx env`).

Results move with the host (float kernels are chosen per CPU, thread counts change reduction
orders), so every ``--json`` report carries this beside its figures.
"""
from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

# Packages whose versions move figures; the full list is hashed into ``packages_sha256``.
KEY_PACKAGES = ("torch", "torchvision", "effdet", "timm", "numpy", "scipy", "scikit-learn", "opencv-python-headless",
                "pycocotools", "safetensors", "sqlite-utils", "onnxruntime")
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "ATEN_CPU_CAPABILITY",
               "OPENBLAS_CORETYPE", "OMP_WAIT_POLICY")
_ROOT = Path(__file__).resolve().parents[1]


def installed_packages() -> dict[str, str]:
    """Every installed distribution, name (lower case) -> version."""
    found = {}
    for d in metadata.distributions():
        name = (d.metadata["Name"] or "").lower().replace("_", "-")
        if name:
            found[name] = d.version
    return dict(sorted(found.items()))


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _commit() -> str | None:
    if not (_ROOT / ".git").exists():
        return None
    try:
        p = subprocess.run(["git", "-C", str(_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(_ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if p.returncode != 0:
        return None
    return p.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def _torch() -> dict:
    # only a command that already loaded torch reports its live settings (importing it costs seconds)
    torch = sys.modules.get("torch")
    if torch is None:
        return {}
    return {"threads": torch.get_num_threads(), "interop_threads": torch.get_num_interop_threads(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability()}


def environment(full: bool = False) -> dict:
    """The environment of this process; ``full`` lists every installed package."""
    pkgs = installed_packages()
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        cores = os.cpu_count()
    env = {
        "python": platform.python_version(), "platform": platform.platform(), "machine": platform.machine(),
        "cpu": cpu_model(), "cores": cores, "torch": _torch(),
        "vars": {k: os.environ[k] for k in THREAD_VARS if k in os.environ},
        "packages": {k: pkgs[k] for k in KEY_PACKAGES if k in pkgs},
        "packages_sha256": hashlib.sha256("\n".join(f"{k}=={v}" for k, v in pkgs.items()).encode()).hexdigest()[:16],
        "commit": _commit(),
    }
    if full:
        env["all_packages"] = pkgs
    return env


def with_environment(obj):
    """``obj`` with an ``env`` key added (dicts only; one it already has is kept)."""
    if isinstance(obj, dict) and "env" not in obj:
        return {**obj, "env": environment()}
    return obj
