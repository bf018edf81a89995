"""Ballistic update (Treiber & Kanagaraj 2015) with a documented safety bound, docs/model.md section 2.

Safety bound: after the step, a follower must be able to stop behind where its leader would
stop if both braked at the emergency deceleration bE,

    v'^2 <= v_l'^2 + 2*bE*g'     and     g' >= 0,

with g' the bumper-to-bumper gap after the step and (x_l', v_l') the leader's state after its
own update (leaders are integrated first; the front vehicle of a ring lane sees its leader,
the lane's last vehicle, as it was before the step, which is conservative while nobody brakes
harder than bE). If the commanded step breaks either condition, the
largest v' that satisfies both under constant acceleration within the step is taken instead,
and the intervention is counted. If that means stopping within the step, the vehicle stops
at the latest where g' >= 0 holds; a stop that needs more than bE is counted as a hard stop
(the premise of the bound, leaders braking at most at bE, was broken). A collision, a
vehicle found overlapping its leader, cannot arise from this update and is counted if it does.
"""
import math

from microsim.jit_cache import kernel


HARD_STOP_RTOL = 1e-9  # [-] relative slack of the hard-stop test v^2 <= 2 bE G


@kernel
def ballistic(x, v, acc, dt):
    """(x', v') of one ballistic step; a vehicle whose speed would turn negative stops inside the step."""
    v_new = v + acc * dt
    stops = v_new < 0.0  # then acc < 0: the vehicle stops at x - v^2/(2 acc)
    # both outcomes are worked out and one is selected, with no branch: a stopped vehicle in a
    # jam stops or creeps on the sign of its noise, which no branch predictor can guess
    x_stop = x - v * v / (2.0 * (acc if stops else -1.0))
    x_go = x + v * dt + 0.5 * acc * dt * dt
    return (x_stop if stops else x_go), (0.0 if stops else v_new)


@kernel
def safe_step(x, v, acc, dt, has_leader, x_lead_new, v_lead_new, length, b_emerg):
    """Ballistic step under the safety bound; returns (x', v', code): 0 free, 1 bounded,
    2 bounded by a stop harder than bE, 3 collision (the vehicle already overlapped its leader)."""
    x_new, v_new = ballistic(x, v, acc, dt)
    if not has_leader:
        return x_new, v_new, 0
    g_new = x_lead_new - length - x_new
    if g_new >= 0.0 and v_new * v_new <= v_lead_new * v_lead_new + 2.0 * b_emerg * g_new:
        return x_new, v_new, 0
    G = x_lead_new - length - x  # room ahead of the current position
    # v'^2 + bE*dt*v' - (v_l'^2 + 2 bE G - bE dt v) <= 0 with g' = G - (v + v') dt/2
    bd = b_emerg * dt
    disc = bd * bd + 4.0 * (v_lead_new * v_lead_new + 2.0 * b_emerg * G - bd * v)
    v_s = 0.5 * (-bd + math.sqrt(disc)) if disc > 0.0 else 0.0
    v_s = min(v_s, 2.0 * G / dt - v, v_new)
    # the bounded positions below are at most the leader's bumper in exact arithmetic; the min keeps
    # them there after rounding, which could otherwise end a step an ulp inside it (g' < 0)
    bumper = x_lead_new - length
    if v_s > 0.0:
        return min(x + 0.5 * (v + v_s) * dt, bumper), v_s, 1
    if G >= 0.5 * v * dt:
        return min(x + 0.5 * v * dt, bumper), 0.0, 1
    # stopping at deceleration v/dt overruns: stop at the leader's bumper, which takes v^2/(2G)
    if G >= 0.0:
        # a relative tolerance keeps a stop at exactly bE from being classified by rounding
        return min(x + G, bumper), 0.0, 1 if v * v <= 2.0 * b_emerg * G + HARD_STOP_RTOL * v * v else 2
    return x, 0.0, 3
