"""Is this frame of a known scene? The novelty scores and their calibrated monitor (`monitor`),
the stream-level hysteresis that turns frame scores into known/unknown states, the OOD metrics
(AUROC, FPR at 95 % TPR), and the base stack's monitor fit (`base_fit`). Imports `detector`
only (and `adapt.config` for defaults)."""
