"""Longitudinal driving models as pure math: scalar @njit functions and frozen parameter holders."""
from controllers import jit_cache

jit_cache.configure()  # before any @njit(cache=True) below is decorated

from controllers.validation import ConfigError  # noqa: E402
from controllers.idm import IDMParams
from controllers.follower_stopper import FollowerStopperParams, command_speed

__all__ = ["ConfigError", "IDMParams", "FollowerStopperParams", "command_speed"]
