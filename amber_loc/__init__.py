"""AnyAmber tracker and baselines (filled by later work: problem, PGO, trackers, networks)."""

__all__: list[str] = []
