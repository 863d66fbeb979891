"""Virtual EM sensors: anchor frames on the body surface composed with skin-to-sensor offsets."""
