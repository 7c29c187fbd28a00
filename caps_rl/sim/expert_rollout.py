"""Proposal simulation for the expert (step 3 of ``Expert.plan``): the time base and the
longitudinal model (IDM, ACC variant), vectorised over proposals x agents (one loop over time,
none over simulator copies).
"""

from __future__ import annotations

import numpy as np

from caps_rl.sim.lane_geometry import BRANCH_DS

# -- time base --------------------------------------------------------------------------------
SIM_DT = 0.1  # [s] proposal simulation step
HORIZON_S = 4.0  # [s] proposal simulation horizon
N_SIM = int(round(HORIZON_S / SIM_DT))  # 40 steps

# -- longitudinal model (IDM / ACC) -----------------------------------------------------------
A_MAX = 3.0  # [m/s2] IDM maximum acceleration
B_COMFORT = 3.0  # [m/s2] IDM comfortable deceleration
B_MAX = 8.0  # [m/s2] hardest braking the ego can do (Scenario.ACCEL_RANGE)
IDM_DELTA = 4  # [-] (hard-wired as r2 * r2 in the loop)
IDM_HEADWAY = 1.3  # [s]
IDM_S0 = 3.0  # [m] jam distance (bumper to bumper)


def idm_rollout(v0: float, wall, a_hi, path_d, inv_v_des, agents=None):
    """Every proposal driven N_SIM steps of SIM_DT with IDM (ACC variant) behind its leader.

    wall [P]: station of a standing obstacle (dead end, yield line); a_hi [P]: acceleration cap;
    path_d, inv_v_des [P, K]: lateral offset of the path and 1 / desired speed at each station
    (BRANCH_DS apart); agents: None or the forecasts along each proposal [P, A, T + 1]: station,
    station of the rear bumper less half the ego, lateral offset, corridor half width (< 0 where
    never a leader) and speed along the path.
    Returns station, speed [P, T + 1], acceleration, gap to the leader (or wall), closing speed [P, T].
    """
    n_p, n_k = path_d.shape
    n_a = 0 if agents is None else agents[0].shape[1]
    # leader candidates, time-major [5, T + 1, P, 1 + A] (contiguous per step); column 0 is the
    # wall: a standing leader, always ahead and overlapping (argmin takes the first of equal gaps,
    # so a tie goes to the wall, as does "an agent only leads when it is closer than the wall")
    cand = np.empty((5, N_SIM + 1, n_p, 1 + n_a))
    for c, wall_value in zip(cand, (np.inf, wall, 0.0, np.inf, 0.0), strict=True):
        c[..., 0] = wall_value
    if agents is not None:
        for c, x in zip(cand, agents, strict=True):
            c[..., 1:] = x.transpose(2, 0, 1)
    cand_s, cand_gap, cand_lat, cand_half, cand_vs = cand
    no_gap = np.full((n_p, 1 + n_a), np.inf)
    row_a = np.arange(n_p) * (1 + n_a)  # row offsets into a flattened [P, 1 + A] step
    table = np.stack([path_d, inv_v_des], axis=-1).reshape(-1, 2)  # [P*K, 2]: one gather a step
    row_k = np.arange(n_p) * n_k
    # the model's constants as [P] vectors: numpy takes array operands faster than Python scalars
    consts = np.array(
        [
            0.0,
            1.0,
            0.1,
            A_MAX,
            -B_COMFORT,
            IDM_S0,
            IDM_HEADWAY,
            1.0 / (2.0 * np.sqrt(A_MAX * B_COMFORT)),
            -0.5,
            B_COMFORT,
            1 / B_COMFORT,
            -1.0 / SIM_DT,
            -B_MAX,
            SIM_DT,
            0.5 * SIM_DT,
        ]
    )
    (
        zero,
        one,
        gap_min,
        a_max,
        free_min,
        jam,
        headway,
        inv_2sab,
        cah,
        b_comf,
        inv_b_comf,
        stop,
        b_max,
        dt,
        half_dt,
    ) = np.repeat(consts[:, None], n_p, axis=1)
    s_e = np.zeros((N_SIM + 1, n_p))
    v_e = np.zeros((N_SIM + 1, n_p))
    v_e[0] = v0
    a_e, gap_t, dv_t = (np.empty((N_SIM, n_p)) for _ in range(3))
    for t in range(N_SIM):
        s, v = s_e[t], v_e[t]
        ki = np.minimum((s * (1.0 / BRANCH_DS)).astype(np.intp), n_k - 1)
        d_now, inv_vdes = table.take(ki + row_k, axis=0).T
        # leader: nearest candidate ahead overlapping the ego's current lateral offset
        sc = s[:, None]
        ahead = cand_s[t] > sc
        ahead &= np.abs(cand_lat[t] - d_now[:, None]) < cand_half[t]
        g = np.where(ahead, cand_gap[t] - sc, no_gap)
        ia = g.argmin(axis=1) + row_a
        gap = g.take(ia)
        dv = np.subtract(v, cand_vs[t].take(ia), out=dv_t[t])
        gap_t[t] = gap
        inv_gap = one / np.maximum(gap, gap_min)  # 0 on a free road
        # IDM: free-road term (capped braking above the desired speed) + interaction
        r2 = v * inv_vdes
        r2 *= r2
        free = np.maximum(a_max - a_max * r2 * r2, free_min)  # IDM_DELTA = 4
        s_star = jam + np.maximum(v * (headway + dv * inv_2sab), zero)
        a_idm = free - a_max * (s_star * inv_gap) ** 2
        # ACC model (Kesting et al. 2010, coolness 1): no over-braking where the constant-
        # acceleration heuristic (leader at constant speed) finds the situation uncritical
        a_cah = np.maximum(dv, zero) ** 2 * (cah * inv_gap)
        acc = np.where(
            a_idm >= a_cah, a_idm, a_cah + b_comf * np.tanh((a_idm - a_cah) * inv_b_comf)
        )
        acc = np.maximum(
            np.minimum(acc, a_hi), np.maximum(v * stop, b_max), out=a_e[t]
        )  # never reverse
        v_next = np.add(v, acc * dt, out=v_e[t + 1])
        np.add(s, (v + v_next) * half_dt, out=s_e[t + 1])
    return s_e.T, v_e.T, a_e.T, gap_t.T, dv_t.T
