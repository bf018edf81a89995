"""Follower Stopper (Stern et al. 2018) with the paper's gap recovery, docs/model.md section 5."""
from controllers.kernel import kernel

NO_LEADER_GAP = 100.0  # [m] gap the authors use when there is no leader (with v_lead = v)


# the paper's band constants (Stern et al. 2018 as the authors set them), the defaults of the
# av.fs.* keys (microsim/config.py FollowerStopperParams)
DX10, DX20, DX30 = 4.5, 5.25, 6.0  # band base distances [m]
D1, D2, D3 = 1.5, 1.0, 0.5         # band decelerations [m/s^2]
A_MAX = 1.0                        # bound of the lower-level control [m/s^2]
GAP_RECOVERY = 0.001               # the paper's gap-recovery gain c; 0 gives the original controller [1/(m s)]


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
    return fs_command_speed(float(gap), float(v), float(v_lead), float(u), float(c), DX10, DX20, DX30, D1, D2, D3)
