"""EMP fitting: energy terms, stage 1 (EM-local), stage 2 (world alignment), smoothing."""
