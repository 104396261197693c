"""Files of a run: bags, per-step histories, result files, replay, atomic writes, the PDTC checkpoint."""
