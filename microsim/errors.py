"""The project's one family of user errors, and the two checks every config field uses.

Everything a user can get wrong (a config value, a snapshot or policy file, a training
checkpoint, a dataset chunk, an optional dependency that is not installed) raises a subclass of
`UserError`; each command-line tool catches that base once and prints its one-line message
with exit status 2 (microsim/cli/tool.py). A message names the key or file, the value and what
is allowed.
"""


class UserError(ValueError):
    """Bad input from the user: the message says what was wrong and what is allowed."""


class ConfigError(UserError):
    """An invalid configuration value; the message names the key, the value and what is allowed.

    A config class names its own fields (`key`, at the start of the message); a config that
    holds it as a field adds that field's name in front (`within`), so the user reads the dotted
    path they typed (`scenario.av.fs.c` inside a training config, `av.fs.c` in a scenario)."""

    def __init__(self, message, key=None):
        super().__init__(message)
        self.key = key

    def within(self, prefix):
        """The same error as seen from the config that holds this one as its field `prefix`."""
        msg = str(self)
        if self.key is None or not msg.startswith(self.key):
            return self
        return ConfigError(f"{prefix}.{msg}", f"{prefix}.{self.key}")


class DependencyError(UserError):
    """An optional dependency (an extra of setup.cfg) that the request needs is not installed."""


class SnapshotError(UserError):
    """A snapshot file is corrupt or does not fit the scenario."""


class CheckpointError(UserError):
    """A training checkpoint is corrupt or belongs to another configuration."""


class DatasetError(UserError):
    """A data chunk on disk is missing or corrupt."""


def check_range(key, value, lo=None, hi=None, lo_open=False, hi_open=False):
    """Raise ConfigError unless lo <= value <= hi (strict where *_open)."""
    ok = True
    if lo is not None:
        ok = ok and (value > lo if lo_open else value >= lo)
    if hi is not None:
        ok = ok and (value < hi if hi_open else value <= hi)
    if value != value:  # NaN
        ok = False
    if not ok:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise ConfigError(f"{key}={value!r} is out of range; allowed {left}{lo_s}, {hi_s}{right}", key)


def check_choice(key, value, choices):
    """Raise ConfigError unless value is one of choices."""
    if value not in choices:
        raise ConfigError(f"{key}={value!r} is not allowed; choose one of {', '.join(map(str, choices))}", key)
