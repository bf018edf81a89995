"""The simulator's modes: strings in configs and on the command line, these IntEnums from
`params.pack` into the kernels (stored as floats in the parameter row, compared as ints)."""
from enum import IntEnum


class _Mode(IntEnum):
    @classmethod
    def names(cls):
        """The config spellings, in code order."""
        return tuple(m.name.lower().replace("_", "-") for m in cls)

    @classmethod
    def of(cls, name):
        """The member for a config spelling ("paper-code" -> PAPER_CODE)."""
        return cls[name.upper().replace("-", "_")]


class RoadKind(_Mode):
    RING = 0
    HIGHWAY = 1


class Controller(_Mode):
    IDM = 0      # all-human baseline: no vehicle converted
    FS = 1       # Follower Stopper with a fixed U (av.u)
    EXPERT = 2   # Follower Stopper with U = the slow segment's speed (non-local)
    POLICY = 3   # a learned MLP policy file
    EXTERNAL = 4  # the caller's accelerations, one per AV each step (microsim/external.py)


class Headways(_Mode):
    DETERMINISTIC = 0
    POISSON = 1


class LimitModel(_Mode):
    CAP = 0      # the paper's system: a = min(a, (limit - v)/dt), v0 unchanged
    DESIRED = 1  # SUMO's IDM: v0 = min(v0, limit)
