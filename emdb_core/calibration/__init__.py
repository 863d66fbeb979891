"""Calibration: Apriltag tracking in the studio, the EM source offset, body shape, skin-to-sensor offsets."""
