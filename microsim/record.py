"""Decimated trajectory record (t, x, lane, v, AV flag) of one scenario, for plots."""
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


class Record(NamedTuple):
    """What the kernel writes: a frame every `every` steps of the evaluation window (0 = none)."""
    every: int
    x: np.ndarray      # (B, F, N) float32 [m]
    v: np.ndarray      # (B, F, N) float32 [m/s]
    lane: np.ndarray   # (B, F, N) int8, -1 = empty slot
    av: np.ndarray     # (B, F, N) bool


@dataclass(frozen=True)
class Trajectory:
    """Frames of one scenario: t (F,) [s]; x, v (F, N) [m], [m/s]; lane (F, N) int8, -1 = empty slot; av (F, N) bool."""
    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    lane: np.ndarray
    av: np.ndarray
    lanes: int
    length: float       # plotted road length [m]
    ring: bool

    def points(self, lane):
        """(t, x, v, av) of every recorded vehicle-frame in one lane, flattened."""
        f, i = np.nonzero(self.lane == lane)
        return self.t[f], self.x[f, i], self.v[f, i], self.av[f, i]


class RecordBuffers:
    """Preallocated (B, F, N) buffers the kernel writes every `every` steps."""

    def __init__(self, batch, frames, capacity, every):
        self.every = every
        self.x = np.zeros((batch, frames, capacity), np.float32)
        self.v = np.zeros((batch, frames, capacity), np.float32)
        self.lane = np.full((batch, frames, capacity), -1, np.int8)
        self.av = np.zeros((batch, frames, capacity), np.bool_)

    def arrays(self):
        return Record(int(self.every), self.x, self.v, self.lane, self.av)

    @classmethod
    def none(cls, batch, capacity):
        return cls(batch, 0, capacity, 0)

    def trajectory(self, b, t0, dt, lanes, length, ring):
        frames = self.x.shape[1]
        t = t0 + np.arange(frames) * self.every * dt
        return Trajectory(t, self.x[b], self.v[b], self.lane[b], self.av[b], lanes, length, ring)
