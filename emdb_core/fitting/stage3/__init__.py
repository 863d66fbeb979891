"""Stage 3: pixel-level refinement of the stage 2 fit with a neural implicit human and background
(Vid2Avatar-style; paper "Stage 3: Pixel-Level Refinement", supplementary "EMP Implementation
Details").

``config`` (presets), ``frames`` (images, masks and rays of a chunk), ``skinning`` (the SMPL
deformation and inverse LBS), ``fields`` (human SDF + texture, NeRF++ background), ``rendering``
(ray sampling, SDF-to-density, compositing), ``optimise`` (E_S3 over one chunk), ``chunks`` (splitting
and merging a sequence), ``silhouettes`` (IoU against the person masks).
"""
