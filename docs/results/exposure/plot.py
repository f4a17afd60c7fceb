"""The learning-curve figure and table from curve.py's JSON outputs (one or more files, merged).

    python docs/results/exposure/plot.py OUT.png A.json [B.json ...] > table.md
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from adapt.study.exposure_plot import figure, table

if len(sys.argv) < 3:
    sys.exit(__doc__.split("\n\n")[1])
runs = [json.loads(Path(p).read_text()) for p in sys.argv[2:]]
figure(runs, Path(sys.argv[1]))
print(table(runs), end="")
