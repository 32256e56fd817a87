"""RL controllers on top of the env and trackers.

* :mod:`agents.vec_env` ``SwarmVecEnv``: one SB3 vec slot per robot, constant slot count.
* :mod:`agents.policy` ``NeighbourSetExtractor``: permutation-invariant neighbour features.
* :mod:`agents.config` ``TrainConfig`` (``configs/train/*.yaml``), :mod:`agents.train`.
* :mod:`agents.callbacks` curriculum over robot counts, checkpoints, training curve.
* :mod:`agents.evaluate` task success per tracker (``amber evaluate``).
* :mod:`agents.bench` ``amber bench loop``; :mod:`agents.rllib` the Ray RLlib entry point.

Importing the package imports nothing heavy; SB3 loads with the submodules that need it.
"""

__all__: list[str] = []
