"""The aggregated DAgger dataset: in memory for sampling, appended to disk one chunk per epoch."""
import numpy as np

from microsim.errors import DatasetError
from microsim.io import write_npz


class Dataset:
    """(observation, expert action) pairs; grows by whole chunks, never loses one."""

    def __init__(self, dim):
        self.dim = dim
        self._obs = np.zeros((0, dim), np.float32)
        self._act = np.zeros(0, np.float32)
        self.n = 0
        self.steps = 0   # simulation steps the pairs came from (the paper's sample count)

    def add(self, obs, act, steps):
        obs = np.asarray(obs, np.float32).reshape(-1, self.dim)
        act = np.asarray(act, np.float32).reshape(-1)
        need = self.n + len(act)
        if need > len(self._act):
            cap = max(need, 2 * len(self._act), 1024)
            o, a = np.zeros((cap, self.dim), np.float32), np.zeros(cap, np.float32)
            o[:self.n], a[:self.n] = self._obs[:self.n], self._act[:self.n]
            self._obs, self._act = o, a
        self._obs[self.n:need], self._act[self.n:need] = obs, act
        self.n = need
        self.steps += steps

    @property
    def obs(self):
        return self._obs[:self.n]

    @property
    def act(self):
        return self._act[:self.n]

    def sample(self, rng, batch):
        idx = rng.integers(0, self.n, batch)
        return self._obs[idx], self._act[idx]


def write_chunk(path, obs, act, steps):
    """One epoch's new pairs, written atomically."""
    write_npz(path, obs=np.asarray(obs, np.float32), act=np.asarray(act, np.float32), steps=np.array(steps))


def read_chunk(path, dim, n_expected):
    try:
        with np.load(path, allow_pickle=False) as z:
            obs, act, steps = z["obs"], z["act"], int(z["steps"])
    except (OSError, KeyError, ValueError) as e:
        raise DatasetError(f"data chunk {path} is missing or unreadable: {e}") from None
    if obs.shape != (n_expected, dim) or act.shape != (n_expected,):
        raise DatasetError(f"data chunk {path} holds {obs.shape} / {act.shape}, the checkpoint expects "
                           f"({n_expected}, {dim})")
    return obs, act, steps
