"""How much of bare ONNX adaptive inference (`OnnxDetector.predict`, batch 1, as `rgbx agent-bench`
times it) is spent outside the five calls that `agent_split.py` counts as shared (`inputs`, ONNX
`frame` and `fused_outputs`, `decode`, `route`): predict's own glue. Prints one line.

    OMP_NUM_THREADS=1 python docs/results/onnx/bare_glue.py [--frames N]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from adapt.study.agent_bench import _frames
from detector.checkpoint import load_models
from detector.data import prepare_samples, to_unit
from detector.onnx_runtime import exported

STACK = Path(__file__).resolve().parents[3] / "adapt" / "stacks" / "demo-deploy-night"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    a = ap.parse_args()
    torch.set_num_threads(1)
    m = load_models(STACK, torch.device("cpu"))
    m.eval()
    samples = _frames("day", a.frames, m.image_size, 0)
    ps = prepare_samples(samples, len(samples), m.image_size, m.class_names)
    rgb, x = to_unit(ps.rgb), to_unit(ps.x)
    inside = [0.0]
    with exported(m, STACK, 1) as onnx, torch.no_grad():
        for obj, name in ((m, "inputs"), (onnx, "frame"), (onnx, "fused_outputs"), (m, "decode"), (m, "route")):
            f = getattr(obj, name)

            def timed(*args, _f=f, **kw):
                t0 = time.perf_counter()
                out = _f(*args, **kw)
                inside[0] += time.perf_counter() - t0
                return out
            setattr(obj, name, timed)
        onnx.predict(rgb[:1], x[:1], "adaptive")
        inside[0] = 0.0
        t0 = time.perf_counter()
        for i in range(len(rgb)):
            onnx.predict(rgb[i:i + 1], x[i:i + 1], "adaptive")
        loop = time.perf_counter() - t0
    n = len(rgb)
    print(f"bare predict {1000 * loop / n:.3f} ms/frame; the five calls {1000 * inside[0] / n:.3f}; "
          f"predict's own glue {1000 * (loop - inside[0]) / n:.3f}")


if __name__ == "__main__":
    main()
