"""Reference signals by tick."""
