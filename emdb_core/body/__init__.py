"""Body model: SMPL (real files or the embedded procedural model in SMPL's layout) via smplx."""
