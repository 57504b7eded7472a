"""interferometer."""
