"""A run read back after it: its bag as per-step arrays, its result.json."""
