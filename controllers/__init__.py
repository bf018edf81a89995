"""Longitudinal driving models as pure math: scalar @njit functions and frozen parameter holders."""
from controllers.validation import ConfigError
from controllers.idm import IDMParams
from controllers.follower_stopper import FollowerStopperParams, command_speed

__all__ = ["ConfigError", "IDMParams", "FollowerStopperParams", "command_speed"]
