"""Experiments and reports, free to change: leave-one-scene-out (`loso`, `loso_report`), the
stages they share with the demo (`stages`: world, base stack, agent config), `rgbx demo`, the
learning curve (`exposure*`), figures (`viz`), the agent benchmark and on-road scoring. Nothing
in `agent`, `job` or `novelty` imports from here."""
