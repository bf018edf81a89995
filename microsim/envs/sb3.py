"""SB3VecEnv: Stable-Baselines3's VecEnv protocol over a MixedAutonomyVectorEnv, whose batch steps
in one kernel call (no process or per-env loop). SB3 resets a finished env inside the step and
keeps its last observation in info["terminal_observation"], with info["TimeLimit.truncated"] when
the episode ended by the horizon alone: the native env's SAME_STEP autoreset, translated."""
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv

from microsim.errors import ConfigError


def _split(info, num_envs):
    """Per-env dicts from a gymnasium vector info (values with `_key` masks)."""
    out = [{} for _ in range(num_envs)]
    for k, v in info.items():
        if k.startswith("_") or k in ("final_obs", "final_info"):
            continue
        have = info.get("_" + k, np.ones(num_envs, np.bool_))
        for i in np.flatnonzero(have):
            out[i][k] = v[i]
    return out


class SB3VecEnv(VecEnv):
    def __init__(self, venv):
        if venv.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ConfigError(f"autoreset_mode={venv.autoreset_mode.value!r} cannot drive SB3, which resets finished "
                              f"envs inside the step; use {AutoresetMode.SAME_STEP.value!r}", "autoreset_mode")
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self.actions = None

    def reset(self):
        seeds = None if all(s is None for s in self._seeds) else self._seeds
        options = self._options[0] if any(self._options) else None
        obs, info = self.venv.reset(seed=seeds, options=options)
        self.reset_infos = _split(info, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions):
        self.actions = actions

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.venv.step(self.actions)
        done = terminated | truncated
        infos = _split(info, self.num_envs)
        if done.any():
            final = _split(info["final_info"], self.num_envs)
        for i in np.flatnonzero(done):
            # the top level holds the new episode's reset; the ended episode's step is in final_*
            self.reset_infos[i], infos[i] = infos[i], final[i]
            infos[i]["terminal_observation"] = info["final_obs"][i]
        for i in range(self.num_envs):
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, reward.astype(np.float32), done, infos

    def close(self):
        self.venv.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name, value, indices=None):
        setattr(self.venv, attr_name, value)  # one native env holds every sub-env's settings

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._get_indices(indices)]

    def get_images(self):
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs
