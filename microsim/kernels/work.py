"""The step's scratch buffers: `Work`, one NamedTuple of (B, ...) arrays the kernels write every
step and no snapshot keeps, and `make_work`, which lays them out for the kernels' passes."""
from typing import NamedTuple

import numpy as np

from microsim.errors import ConfigError
from microsim.kernels import lane_change as LC
from microsim.kernels import lane_passes as LP


class Work(NamedTuple):
    """Per-step scratch buffers (B, N); never part of a snapshot. The first five are column views of
    slot_rec, so that the values of one slot share a cache line: one line a vehicle, not six
    (six separate arrays were measured slower: docs/performance-log.md)."""
    a_cmd: np.ndarray    # float64 commanded noise-free acceleration [m/s^2]
    a_raw: np.ndarray    # float64 raw command before noise and failsafes (the paper's |accel|) [m/s^2]
    noise: np.ndarray    # float64 this step's noise [m/s^2]
    free_term: np.ndarray  # float64 IDM free-road term under the local limit [m/s^2]
    cap: np.ndarray      # float64 acceleration cap from the posted limits (+inf: none) [m/s^2]
    slot_rec: np.ndarray  # (B, N, REC_COLS) float64 the record the five above are columns of (lane_passes.REC_*)
    prop: np.ndarray     # int32 proposing slots, in priority order
    prop_tl: np.ndarray  # int32 target lane of each proposal
    prop_j: np.ndarray   # int32 insertion index in the target lane
    prop_nf: np.ndarray  # int32 new follower slot of the proposal, -1 = none
    prop_a: np.ndarray   # float64 acceleration in the target lane [m/s^2]
    prop_raw: np.ndarray  # float64 its raw IDM value [m/s^2]
    lc_rows: np.ndarray  # (B, CANDIDATE_ROWS, N) int32 propose's per-candidate scratch (lane_change)
    lc_x: np.ndarray     # (B, L, N + WINDOW) float64 propose's lane-ordered positions, padded with -inf [m]
    tmp: np.ndarray      # int32 merge buffer
    inc: np.ndarray      # int32 incoming slots of one lane
    obs_in: np.ndarray   # (B, D) float64 policy input of the AV being evaluated
    mlp_a: np.ndarray    # (B, W) float64 MLP scratch
    mlp_b: np.ndarray    # (B, W) float64 MLP scratch
    ext_a: np.ndarray    # float64 input: the caller's acceleration for each AV slot, controller "external" [m/s^2]
    eval_sums: np.ndarray  # (B, N_SUMS) int64 this step's exact fixed-point sums over the evaluated vehicle-steps (lane_passes.evaluation_sums)
    rows: np.ndarray     # (B, K, LANE_ROWS, LANE_RUN) float64 the run of a lane being stepped, in lane order
    #                      (microsim.kernels.lane_passes): K = lanes + 1 on a multi-lane road, where a lane
    #                      that fits in one run keeps rows [l] from the accelerations to the move, else 1
    row_flags: np.ndarray  # (B, K, FLAG_ROWS, LANE_RUN) uint8 its flags, in the same order
    row_seeds: np.ndarray  # (B, K, LANE_RUN) uint64 its stream seeds, where its slots are not consecutive (lane_passes.stream_seeds)
    lane_moved: np.ndarray  # (B, L) uint8 1 where this step's lane changes rebuilt the lane (lane_change)
    yield_x: np.ndarray  # float64 the changer a human makes room for: its position, +inf: none (yielding) [m]
    yield_v: np.ndarray  # float64 and its speed [m/s]


def make_work(batch, lanes, capacity, input_dim=3, mlp_width=1, lane_run=LP.LANE_RUN):
    B, N = batch, capacity
    if N > LP.MAX_VEHICLES:  # the step's fixed-point sums would overflow (lane_passes.FINE_SCALE)
        raise ConfigError(f"capacity={N} vehicle slots a scenario; allowed: at most {LP.MAX_VEHICLES}", "capacity")
    f = lambda: np.zeros((B, N))
    i = lambda: np.zeros((B, N), np.int32)
    rec = np.zeros((B, N, LP.REC_COLS))  # one 64-byte record per slot; the five fields are column views of it
    K = lanes + 1 if lanes > 1 else 1  # rows for each lane of a multi-lane road, and one shared (step.advance_lanes)
    return Work(a_cmd=rec[:, :, LP.REC_A_CMD], a_raw=rec[:, :, LP.REC_A_RAW],
                noise=rec[:, :, LP.REC_NOISE], free_term=rec[:, :, LP.REC_FREE], cap=rec[:, :, LP.REC_CAP], slot_rec=rec,
                prop=i(), prop_tl=i(), prop_j=i(),
                prop_nf=i(), prop_a=f(), prop_raw=f(), lc_rows=np.zeros((B, LC.CANDIDATE_ROWS, N), np.int32),
                lc_x=np.zeros((B, lanes, N + LC.WINDOW)), tmp=i(), inc=i(), obs_in=np.zeros((B, input_dim)),
                mlp_a=np.zeros((B, mlp_width)), mlp_b=np.zeros((B, mlp_width)),
                ext_a=f(),
                eval_sums=np.zeros((B, LP.N_SUMS), np.int64), rows=np.zeros((B, K, LP.LANE_ROWS, lane_run)),
                row_flags=np.zeros((B, K, LP.FLAG_ROWS, lane_run), np.uint8), row_seeds=np.zeros((B, K, lane_run), np.uint64),
                lane_moved=np.zeros((B, lanes), np.uint8),
                yield_x=np.full((B, N), np.inf), yield_v=f())
