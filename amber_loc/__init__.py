"""AnyAmber tracker and baselines: problem graph, PGO, trackers (oracle, EKF, PGO, AnyAmber),
networks, training, evaluation, real-data loaders, and the localization wrapper."""

__all__: list[str] = []
