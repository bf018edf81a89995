"""Reinforcement-learning environments over the batched simulator (extra `[rl]`: gymnasium,
PettingZoo). The only place of the project that imports gymnasium; `import microsim` does not.

- MixedAutonomyVectorEnv: a native gymnasium VectorEnv, one sub-environment per scenario of a batch.
- MixedAutonomyEnv: the same for one scenario, a gymnasium.Env.
- parallel_env(...): a PettingZoo ParallelEnv, one scenario, every controlled AV an agent.
- to_sb3_vec_env(env): Stable-Baselines3's VecEnv over a MixedAutonomyVectorEnv.
- EnvConfig: the env.* keys (env.max_avs, env.action_every, env.reward.<component>).

Importing this package registers `ring-v0`, `i210-v0` and `highway-1lane-v0` with gymnasium.
"""
from microsim.envs.config import EnvConfig, RewardWeights
from microsim.envs.registration import register_all
from microsim.envs.rewards import COMPONENTS
from microsim.envs.single import MixedAutonomyEnv
from microsim.envs.vector import MixedAutonomyVectorEnv

IDS = register_all()


def parallel_env(*args, **kwargs):
    """A MixedAutonomyParallelEnv (microsim/envs/parallel.py); PettingZoo is imported only here."""
    from microsim.envs.parallel import MixedAutonomyParallelEnv
    return MixedAutonomyParallelEnv(*args, **kwargs)


def to_sb3_vec_env(env):
    """Stable-Baselines3's VecEnv over a MixedAutonomyVectorEnv (microsim/envs/sb3.py); SB3 is imported only here."""
    from microsim.envs.sb3 import SB3VecEnv
    return SB3VecEnv(env)


__all__ = ["COMPONENTS", "EnvConfig", "IDS", "MixedAutonomyEnv", "MixedAutonomyVectorEnv", "RewardWeights",
           "parallel_env", "to_sb3_vec_env"]
