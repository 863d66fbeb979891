"""Discovery and validation of raw capture roots."""
