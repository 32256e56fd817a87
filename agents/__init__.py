"""RL controllers on top of the env and trackers (filled by later work)."""

__all__: list[str] = []
