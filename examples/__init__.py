"""The built-in example scenarios (a package, so that an install carries them)."""
