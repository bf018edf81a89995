"""Longitudinal driving models as pure math: scalar numba functions and their constants.

The configs that carry their parameters, with the validation of every value, live in
microsim/config.py (`IDMParams`, `FollowerStopperParams`)."""
from controllers.follower_stopper import command_speed

__all__ = ["command_speed"]
