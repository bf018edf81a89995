"""Follower Stopper (Stern et al. 2018) with the paper's gap recovery, docs/model.md section 5."""
from dataclasses import dataclass

from controllers.kernel import kernel
from controllers.validation import ConfigError, check_range

NO_LEADER_GAP = 100.0  # [m] gap the authors use when there is no leader (with v_lead = v)


@dataclass(frozen=True)
class FollowerStopperParams:
    dx10: float = 4.5     # band-1 base distance [m]
    dx20: float = 5.25    # band-2 base distance [m]
    dx30: float = 6.0     # band-3 base distance [m]
    d1: float = 1.5       # band-1 deceleration [m/s^2]
    d2: float = 1.0       # band-2 deceleration [m/s^2]
    d3: float = 0.5       # band-3 deceleration [m/s^2]
    a_max: float = 1.0    # bound of the lower-level control [m/s^2]
    c: float = 0.001      # gap-recovery gain; 0 gives the original controller [1/(m s)]

    def __post_init__(self):
        for name in ("dx10", "dx20", "dx30"):
            check_range(name, getattr(self, name), 0.0, 100.0)
        if not self.dx10 < self.dx20 < self.dx30:
            bad = "dx10" if not self.dx10 < self.dx20 else "dx20"
            raise ConfigError(f"{bad}={getattr(self, bad)!r} breaks dx10 < dx20 < dx30 "
                              f"(got {self.dx10}, {self.dx20}, {self.dx30})", bad)
        for name in ("d1", "d2", "d3", "a_max"):
            check_range(name, getattr(self, name), 0.0, 20.0, lo_open=True)
        check_range("c", self.c, 0.0, 1.0)


@kernel
def fs_command_speed(gap, v, v_lead, u, c, dx10, dx20, dx30, d1, d2, d3):
    """Stern's v_cmd with the third band v_bar + (U - v_bar)*(h - dx2)/(dx3 - dx2) and U + c*(h - dx3)^2 beyond [m/s]."""
    dv_minus = min(v_lead - v, 0.0)
    dv2 = dv_minus * dv_minus
    dx1 = dx10 + dv2 / (2.0 * d1)
    dx2 = dx20 + dv2 / (2.0 * d2)
    dx3 = dx30 + dv2 / (2.0 * d3)
    v_bar = min(max(v_lead, 0.0), u)
    if gap <= dx1:
        return 0.0
    if gap <= dx2:
        return v_bar * (gap - dx1) / (dx2 - dx1)
    if gap <= dx3:
        return v_bar + (u - v_bar) * (gap - dx2) / (dx3 - dx2)
    e = gap - dx3
    return u + c * e * e


@kernel
def track_speed(v_cmd, v, dt, a_max):
    """Lower-level control a = clip((v_cmd - v)/dt, -a_max, a_max) [m/s^2]."""
    return min(max((v_cmd - v) / dt, -a_max), a_max)


_DEFAULT = FollowerStopperParams()


def command_speed(gap, v, v_lead, u, c=0.0):
    """The Follower Stopper's v_cmd [m/s] for plain floats, with docs/model.md section 5 defaults.

    Parameters
    ----------
    gap : float  bumper-to-bumper gap to the leader [m]
    v : float    own speed [m/s]
    v_lead : float  leader speed [m/s]
    u : float    desired speed U [m/s]
    c : float    gap-recovery gain (0 = original Follower Stopper, 0.001 = the paper's expert)
    """
    p = _DEFAULT
    return fs_command_speed(float(gap), float(v), float(v_lead), float(u), float(c),
                            p.dx10, p.dx20, p.dx30, p.d1, p.d2, p.d3)
