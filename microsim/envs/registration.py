"""gymnasium ids of the presets, registered when microsim.envs is imported (again: no-op):
`gymnasium.make("ring-v0")` gives the single-scenario env, `gymnasium.make_vec("i210-v0",
num_envs=27, vectorization_mode="vector_entry_point")` the native batched one."""
import gymnasium as gym

from microsim import scenarios

VERSION = 0  # bumped when an id's observations, actions, rewards or episodes change meaning [-]
SINGLE = "microsim.envs.single:MixedAutonomyEnv"
VECTOR = "microsim.envs.vector:MixedAutonomyVectorEnv"


def env_id(preset):
    """The versioned kebab-case id of a preset: "highway-1lane" -> "highway-1lane-v0"."""
    return f"{preset}-v{VERSION}"


def register_all():
    """Register every preset not registered yet; returns the ids."""
    ids = []
    for name in scenarios.names():
        i = env_id(name)
        if i not in gym.registry:
            gym.register(id=i, entry_point=SINGLE, vector_entry_point=VECTOR, kwargs={"scenario": name})
        ids.append(i)
    return ids
