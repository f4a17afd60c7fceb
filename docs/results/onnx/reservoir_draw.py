"""One reservoir offer's draw, the seeded NumPy generator it used to build against the hashed draw
it makes now, timed in one run on the same (seed, scene, n) (docs/results/onnx.md):

    python docs/results/onnx/reservoir_draw.py [--offers 20000]
"""
from __future__ import annotations

import argparse
import timeit

from memory.reservoir import ReservoirPolicy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--offers", type=int, default=20000)
    a = ap.parse_args()
    p = ReservoirPolicy(0)
    ns = range(201, 201 + a.offers)  # past a full reservoir of 200: every frame of the scene draws
    old = min(timeit.repeat(lambda: [int(p._rng("night", n).integers(0, n)) for n in ns], number=1, repeat=3))
    new = min(timeit.repeat(lambda: [p._draw("night", n) for n in ns], number=1, repeat=3))
    print(f"seeded generator {1e6 * old / a.offers:.2f} us an offer, hashed draw {1e6 * new / a.offers:.2f} us, "
          f"ratio {old / new:.1f}x (best of 3 runs of {a.offers} offers)")


if __name__ == "__main__":
    main()
