"""Ray RLlib entry point (optional extra ``rllib``): PPO with one policy shared by all robots.

The same env and :class:`~amber_loc.wrappers.LocalizationWrapper` as the SB3 path, wrapped by
``ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv``; every agent maps to the single
module ``"shared"`` (parameter sharing), on RLlib's new API stack (RLModule + Learner,
EnvRunner + ConnectorV2). ``num_env_runners=0`` samples in the driver process (the tested setup
on 2 CPUs); raise it to scale out over a Ray cluster.

Usage::

    from agents.rllib import build_ppo
    algo = build_ppo({"scenario": "cluttered_lab", "num_robots": 4, "tracker": "pgo"})
    for _ in range(10):
        print(algo.train()["env_runners"]["episode_return_mean"])
"""

from __future__ import annotations

from typing import Any

__all__ = ["ENV_NAME", "env_creator", "build_ppo_config", "build_ppo"]

ENV_NAME = "amber_swarm_v0"
SHARED = "shared"


def env_creator(env_config: dict[str, Any]) -> Any:
    """``ParallelPettingZooEnv(LocalizationWrapper(swarm_v0.parallel_env(...)))``.

    ``env_config`` keys: ``scenario``, ``tracker`` (default ``oracle``),
    ``covariance_features``, ``seed``, ``tracker_kwargs``; all others go to the env.
    """
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from amber_env import swarm_v0
    from amber_loc.wrappers import LocalizationWrapper
    cfg = dict(env_config)
    scenario = cfg.pop("scenario", "cluttered_lab")
    tracker = cfg.pop("tracker", "oracle")
    cov = bool(cfg.pop("covariance_features", False))
    seed = cfg.pop("seed", None)
    tkw = dict(cfg.pop("tracker_kwargs", {}) or {})
    env = swarm_v0.parallel_env(scenario, **cfg)
    return ParallelPettingZooEnv(LocalizationWrapper(env, tracker, covariance_features=cov,
                                                     seed=seed, **tkw))


def _shared(agent_id: Any, *args: Any, **kwargs: Any) -> str:
    return SHARED


def build_ppo_config(env_config: dict[str, Any], train_batch: int = 512, minibatch: int = 128,
                     epochs: int = 4, lr: float = 3e-4, num_env_runners: int = 0) -> Any:
    """A ``PPOConfig`` (new API stack) with one module shared by every robot."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env
    register_env(ENV_NAME, env_creator)
    return (PPOConfig()
            .api_stack(enable_rl_module_and_learner=True,
                       enable_env_runner_and_connector_v2=True)
            .environment(ENV_NAME, env_config=env_config)
            .env_runners(num_env_runners=num_env_runners)
            .multi_agent(policies={SHARED}, policy_mapping_fn=_shared)
            .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={SHARED:
                                                                         RLModuleSpec()}))
            .training(train_batch_size_per_learner=train_batch, minibatch_size=minibatch,
                      num_epochs=epochs, lr=lr))


def build_ppo(env_config: dict[str, Any], **kwargs: Any) -> Any:
    """The built PPO algorithm (``ray.init`` is called locally if needed)."""
    import ray
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, ignore_reinit_error=True,
                 log_to_driver=False)
    config = build_ppo_config(env_config, **kwargs)
    return config.build_algo() if hasattr(config, "build_algo") else config.build()
