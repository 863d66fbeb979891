"""Fitting assets: stages 1 and 2 with the ablations and the smoothing (:mod:`.stages`), and stage 3
with EMP, the released fit (:mod:`.refinement`)."""
