"""A primal-dual interior-point method for the stage-wise conic QP of the LTI SCvx subproblem,
with a Riccati recursion for its Newton systems.

Problem (the scaled SCvx subproblem of :mod:`planner.scvx` for a linear time-invariant model,
its objective written stage-wise by :class:`planner.stage_cost.StageCost`)::

    min   sum_{t=0}^{T} (1/2 x_t' Q x_t + q' x_t) + sum_{t<T} 1/2 u_t' R u_t
          + penalty sum_t 1' s_t + c_mu mu
    s.t.  x_{t+1} = A x_t + B u_t,  x_0 = x_init                    (exact: X follows from U)
          lo_t <= u_t <= hi_t                                        (the trust region)
          s_t >= 0,   G_t x_t + g_t <= s_t                           (linearized node rows)
          ||M_c x_t + m0_c|| <= e_c mu + top_c,  t = node_c          (second-order cones)

with ``x: [T+1, n]``, ``u: [T, m]``, ``s: [T+1, q]`` and one global epigraph scalar ``mu``
(only when ``has_mu``; ``e_c`` is 0 or 1). The rendezvous has two cone families: the
certificate surrogate's ``||g_y(x_t)|| <= mu - reach_t`` (``e = 1``) and ``max_range``'s
``||p_t|| <= R`` (``e = 0``). ``Q``, ``R`` are PSD, ``penalty > 0``.

Method. The states are eliminated by the dynamics (``x = x(u)`` by forward simulation, so every
iterate satisfies them to round-off), leaving the decision ``w = (u, mu, s)`` and the cone
constraints ``v = h - G w in K`` (``K``: the non-negative orthant of the box, slack and node
rows, times the second-order cones of dimension ``k+1``) with duals ``z``. The iterates
follow Mehrotra's predictor-corrector method with Nesterov-Todd scaling ``W`` (``W z = W^-1 v =
lam``; Vandenberghe, "The CVXOPT linear and quadratic cone program solvers", sec. 4-5; the
closed forms of the cone's scaling as in ECOS). Each Newton system::

    (P + G' W^-1 W^-T G) dw = rhs

is the Hessian of a stage-wise quadratic in ``(x_t, mu, u_t, s_t)`` subject to the dynamics:
``s_t`` enters its own node's rows only and is eliminated there, ``mu`` is carried as a constant
extra state (``mu_{t+1} = mu_t``, free at ``t = 0``), and the rest is an LQ problem solved by the
Riccati recursion in ``O(T (n+1)^3)``. The factorization is shared by the predictor and the
corrector. The start is primal feasible (``u`` at the box centre, ``s`` and ``mu`` above their
rows), except for cones without ``mu`` (``max_range``) that the start does not satisfy: their
slacks are kept as iterates of their own, shifted inside the cone, with the primal residual
``r_z = v - (h - G w)`` in the Newton system (``zh = z + W^-1 t + Sigma r_z``, ``dv = -r_z -
G dw``), so that it falls with the steps; the dual start is centred (:func:`_dual_start`).
The start's offsets (:data:`S_START`, :data:`MU_START`) and the centred box duals were chosen
on the subproblems of one default-scenario plan of each of ``lambda_obs = 0, 1`` (17-19
iterations on average against 27 for the earlier start).

Everything runs in loops over preallocated arrays compiled by numba: the blocks are at most
``(n+1) x (n+1)``, where a BLAS call or an allocation costs more than its arithmetic.

Stopping: the relative dual residual (the reduced gradient of the Lagrangian, from an adjoint
pass) and the cones' relative primal residual ``r_z`` ``<= tol``, and the gap ``v'z <= tol
max(1, |f|)``. Status: :data:`OPTIMAL`,
:data:`ITERATION_CAP`, :data:`NUMERICAL` (a non-positive pivot or a non-finite iterate).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from planner.riccati import ITERATION_CAP, NUMERICAL, OPTIMAL  # status codes, as numba constants

FAST = {"nsz", "arcp", "contract", "reassoc"}
"""numba's fast-math flags for the dense loops (reassociation lets them vectorize); without
``nnan``/``ninf``, so the infinite step bounds of the cone tests keep their meaning."""

STEP = 0.99
"""Fraction of the step to the cone boundary."""

S_START = 0.1
"""The start's slack above its node rows (``s_t = max(G_t x_t + g_t, 0) + S_START``, in the
rows' own dimensionless units)."""

MU_START = 1.0
"""The start's ``mu`` above its largest cone row, relative: ``mu = (1 + MU_START) top``."""


# ---------------------------------------------------------------- the problem's maps
@njit(cache=True, fastmath=FAST, inline="always")
def _step(A, B, x, u, out):
    """``out[:n] = A x[:n] + B u`` (``out`` may be longer; the rest is left)."""
    n, m = B.shape
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += A[i, j] * x[j]
        for j in range(m):
            acc += B[i, j] * u[j]
        out[i] = acc


@njit(cache=True, fastmath=FAST)
def _simulate(A, B, x0, U, X):
    """``X: [T+1, n]`` of ``x_{t+1} = A x_t + B u_t`` from ``x0``, written in place."""
    X[0] = x0
    for t in range(U.shape[0]):
        _step(A, B, X[t], U[t], X[t + 1])


@njit(cache=True)
def _slacks(X, U, S, mu, lo, hi, G, g, cones, v_hi, v_lo, v_s, v_k, v_c):
    """Cone slacks ``v = h - G w`` in place: box ``hi - u``, ``u - lo`` (``[T, m]``), slack ``s``
    and node rows ``s - G x - g`` (``[T+1, q]``), and the cones ``(e_c mu + top_c, M_c x_t +
    m0_c)`` at their nodes ``t`` (``[nc, k+1]``)."""
    T, m = U.shape
    T1, q = S.shape
    n = X.shape[1]
    for t in range(T):
        for j in range(m):
            v_hi[t, j] = hi[t, j] - U[t, j]
            v_lo[t, j] = U[t, j] - lo[t, j]
    for t in range(T1):
        for j in range(q):
            acc = S[t, j] - g[t, j]
            for i in range(n):
                acc -= G[t, j, i] * X[t, i]
            v_s[t, j] = S[t, j]
            v_k[t, j] = acc
    node, e, top, M, m0 = cones
    for c in range(node.shape[0]):
        t = node[c]
        v_c[c, 0] = e[c] * mu + top[c]
        for r in range(M.shape[1]):
            acc = m0[c, r]
            for i in range(n):
                acc += M[c, r, i] * X[t, i]
            v_c[c, r + 1] = acc


@njit(cache=True, fastmath=FAST)
def _adjoint(A, B, gx, gu, out):
    """Reduced gradient ``out: [T, m]`` of ``sum_t gx_t' x_t + gu_t' u_t`` through the dynamics
    (``x_0`` fixed) for stage gradients ``gx: [T+1, n]``, ``gu: [T, m]``."""
    n, m = B.shape
    T = gu.shape[0]
    lam = gx[T].copy()
    nxt = np.empty(n)
    for t in range(T - 1, -1, -1):
        for j in range(m):
            acc = gu[t, j]
            for i in range(n):
                acc += B[i, j] * lam[i]
            out[t, j] = acc
        for j in range(n):
            acc = gx[t, j]
            for i in range(n):
                acc += A[i, j] * lam[i]
            nxt[j] = acc
        lam[:] = nxt


@njit(cache=True, fastmath=FAST)
def _dual_residual(A, B, Q, q, R, G, cones, X, U, z_hi, z_lo, z_k, z_c, gx, gu, ru):
    """Objective gradients ``gx = Q x + q: [T+1, n]``, ``gu = R u: [T, m]`` and the reduced
    gradient of the Lagrangian in ``u``, ``ru: [T, m]`` (all in place); returns the ``mu``
    part without ``c_mu``, ``-sum_c e_c z_c0``."""
    T1, n = X.shape
    T, m = U.shape
    rx = np.empty((T1, n))
    rmu = 0.0
    for t in range(T1):
        for i in range(n):
            acc = q[i]
            for j in range(n):
                acc += Q[i, j] * X[t, j]
            gx[t, i] = acc
            for j in range(G.shape[1]):
                acc += G[t, j, i] * z_k[t, j]
            rx[t, i] = acc
    node, e, _, M, _ = cones
    for c in range(node.shape[0]):
        t = node[c]
        for i in range(n):
            for r in range(M.shape[1]):
                rx[t, i] -= M[c, r, i] * z_c[c, r + 1]
        rmu -= e[c] * z_c[c, 0]
    du = np.empty((T, m))
    for t in range(T):
        for i in range(m):
            acc = 0.0
            for j in range(m):
                acc += R[i, j] * U[t, j]
            gu[t, i] = acc
            du[t, i] = acc + z_hi[t, i] - z_lo[t, i]
    _adjoint(A, B, rx, du, ru)
    return rmu


# ---------------------------------------------------------------- second-order cone algebra
@njit(cache=True)
def _soc_det(v):
    """``v0^2 - ||v1||^2`` of a cone vector ``v: [k+1]``, as ``(v0 - ||v1||) (v0 + ||v1||)``
    (accurate near the cone's boundary, where the difference of squares cancels)."""
    nv = 0.0
    for i in range(1, v.shape[0]):
        nv += v[i] * v[i]
    nv = np.sqrt(nv)
    return (v[0] - nv) * (v[0] + nv)


@njit(cache=True)
def _soc_scaling(v, z, b):
    """Nesterov-Todd scaling of a cone pair: returns ``(a, eta, det(lam))`` and writes ``b: [k]``,
    with ``W = eta [[a, b'], [b, I + b b' / (1 + a)]]`` (``a^2 - ||b||^2 = 1``), ``W z = W^-1 v =
    lam`` and ``det(lam) = sqrt(det v det z)``."""
    vn = np.sqrt(_soc_det(v))
    zn = np.sqrt(_soc_det(z))
    dot = 0.0
    for i in range(v.shape[0]):
        dot += v[i] * z[i]
    gamma = np.sqrt(0.5 * (1.0 + dot / (vn * zn)))
    a = (v[0] / vn + z[0] / zn) / (2.0 * gamma)
    for i in range(1, v.shape[0]):
        b[i - 1] = (v[i] / vn - z[i] / zn) / (2.0 * gamma)
    return a, np.sqrt(vn / zn), vn * zn


@njit(cache=True)
def _soc_apply(a, b, eta, x, inverse, out):
    """``out = W x`` (``inverse``: ``W^-1 x = J W J x / eta^2``) for the scaling ``(a, b, eta)``."""
    s = -1.0 if inverse else 1.0
    bx = 0.0
    for i in range(b.shape[0]):
        bx += b[i] * x[i + 1]
    f = eta if not inverse else 1.0 / eta
    out[0] = f * (a * x[0] + s * bx)
    c = s * x[0] + bx / (1.0 + a)
    for i in range(b.shape[0]):
        out[i + 1] = f * (x[i + 1] + c * b[i])


@njit(cache=True)
def _soc_step(v, dv):
    """Largest ``alpha`` (``inf`` if none) with ``v + alpha dv`` in the cone, ``v`` interior."""
    a = _soc_det(dv)
    b = v[0] * dv[0]
    for i in range(1, v.shape[0]):
        b -= v[i] * dv[i]
    c = _soc_det(v)
    disc = max(b * b - a * c, 0.0)  # >= 0 in exact arithmetic whenever a root exists
    if a < 0.0:
        return max((-b - np.sqrt(disc)) / a, 0.0)
    if b >= 0.0:
        return np.inf
    if a == 0.0:
        return -c / (2.0 * b)
    return (-b - np.sqrt(disc)) / a


@njit(cache=True)
def _linear_step(v, dv, alpha):
    """``min(alpha, largest step with v + step dv >= 0)`` (elementwise, 2-D arrays)."""
    for i in range(v.shape[0]):
        for j in range(v.shape[1]):
            if dv[i, j] < 0.0:
                alpha = min(alpha, -v[i, j] / dv[i, j])
    return alpha


# ---------------------------------------------------------------- the dual start
@njit(cache=True)
def _dual_start(penalty, c_mu, e, v_hi, v_lo, v_s, v_k, v_c, z):
    """The dual start, written into ``z = (z_hi, z_lo, z_s, z_k, z_c)``: ``z_s + z_k = penalty``
    with ``v o z`` equal on each node row (``tau``); the cones' ``z_c`` multiples of ``v_c^-1``, those
    on ``mu`` (``e_c > 0``) scaled to ``sum_c e_c z_c0 = c_mu``, the others at the mean ``tau``;
    the box duals centred at the mean ``tau`` (their dual residual is left to the Newton steps;
    duals that cancel it instead made the start far from central and cost about 9 more
    iterations on the rendezvous)."""
    z_hi, z_lo, z_s, z_k, z_c = z
    for t in range(v_s.shape[0]):
        for j in range(v_s.shape[1]):
            tau = penalty / (1.0 / v_s[t, j] + 1.0 / v_k[t, j])
            z_s[t, j] = tau / v_s[t, j]
            z_k[t, j] = tau / v_k[t, j]
    tau_b = np.mean(v_s * z_s) if v_s.size else 1.0
    total = 0.0
    for c in range(v_c.shape[0]):  # v^-1 = J v / det(v)
        det = _soc_det(v_c[c])
        z_c[c, 0] = v_c[c, 0] / det
        for i in range(1, v_c.shape[1]):
            z_c[c, i] = -v_c[c, i] / det
        total += e[c] * z_c[c, 0]
    for c in range(v_c.shape[0]):
        z_c[c] *= max(c_mu, 1e-12) / total if e[c] > 0.0 else tau_b
    for t in range(v_hi.shape[0]):
        for j in range(v_hi.shape[1]):
            z_hi[t, j] = tau_b / v_hi[t, j]
            z_lo[t, j] = tau_b / v_lo[t, j]


# ---------------------------------------------------------------- the Newton system
@njit(cache=True, fastmath=FAST, inline="always")
def _dot(x, y, n):
    """``sum_{p<n} x_p y_p``."""
    acc = 0.0
    for p in range(n):
        acc += x[p] * y[p]
    return acc


@njit(cache=True, fastmath=FAST, inline="always")
def _cho_solve(L, x):
    """``x <- (L L')^-1 x`` in place, ``L: [m, m]`` lower triangular, ``x: [m]``."""
    m = x.shape[0]
    for i in range(m):
        acc = x[i]
        for p in range(i):
            acc -= L[i, p] * x[p]
        x[i] = acc / L[i, i]
    for i in range(m - 1, -1, -1):
        acc = x[i]
        for p in range(i + 1, m):
            acc -= L[p, i] * x[p]
        x[i] = acc / L[i, i]


@njit(cache=True, fastmath=FAST)
def _factor(A, B, Y, Rd, n, K, L, Quy):
    """Riccati factorization of ``min sum 1/2 y'Y_t y + 1/2 u'Rd_t u`` s.t. ``y+ = Ah y + Bh u``
    with ``Ah = diag(A, I)``, ``Bh = [B; 0]`` (the extra states are the constant ``mu``) for
    ``Y: [T+1, ny, ny]``, ``Rd: [T, m, m]``: writes the gains ``K: [T, m, ny]``, the Cholesky
    factors ``L: [T, m, m]`` of ``Quu`` and ``Quy: [T, m, ny]``. Returns the cost-to-go
    ``V_0: [ny, ny]`` and ``False`` on a non-positive pivot."""
    T, m = Rd.shape[0], Rd.shape[1]
    ny = Y.shape[1]
    At = np.ascontiguousarray(A.T)  # rows of A' and B': the inner loops run along memory
    Bt = np.ascontiguousarray(B.T)
    V = Y[T].copy()
    VB = np.empty((m, ny))  # (V Bh)' = Bh' V
    VA = np.empty((ny, ny))  # (V Ah)' = Ah' V
    Vn = np.empty((ny, ny))
    col = np.empty(m)
    for t in range(T - 1, -1, -1):
        Lt, Kt, Qt, Yt, Rt = L[t], K[t], Quy[t], Y[t], Rd[t]
        for j in range(ny):  # VB' = Bh' V, VA' = Ah' V (V symmetric)
            Vj = V[j]
            for i in range(m):
                VB[i, j] = _dot(Bt[i], Vj, n)
            for i in range(n):
                VA[i, j] = _dot(At[i], Vj, n)
            for i in range(n, ny):
                VA[i, j] = Vj[i]
        for i in range(m):  # Quu = R + Bh' V Bh, Cholesky in place
            Bi = Bt[i]
            for j in range(i + 1):
                acc = Rt[i, j] + _dot(Bi, VB[j], n)
                for p in range(j):
                    acc -= Lt[i, p] * Lt[j, p]
                if i == j:
                    if not acc > 0.0:
                        return V, False
                    Lt[i, i] = np.sqrt(acc)
                else:
                    Lt[i, j] = acc / Lt[j, j]
        for i in range(m):  # Quy = Bh' V Ah = (Bh' V) Ah
            VBi = VB[i]
            for j in range(n):
                Qt[i, j] = _dot(VBi, At[j], n)
            for j in range(n, ny):
                Qt[i, j] = VBi[j]
        for j in range(ny):  # K = -Quu^-1 Quy
            for i in range(m):
                col[i] = Qt[i, j]
            _cho_solve(Lt, col)
            for i in range(m):
                Kt[i, j] = -col[i]
        for i in range(ny):  # V = Y_t + Ah' V Ah + Quy' K (upper triangle, mirrored)
            VAi = VA[i]
            for j in range(i, ny):
                acc = _dot(VAi, At[j], n) if j < n else VAi[j]
                for p in range(m):
                    acc += Qt[p, i] * Kt[p, j]
                Vn[i, j] = Yt[i, j] + acc
                Vn[j, i] = Vn[i, j]
        V[:] = Vn
    return V, True


@njit(cache=True, fastmath=FAST)
def _riccati_solve(A, B, K, L, Quy, V0, a, b, n, dy, du):
    """The minimizer of ``sum 1/2 y'Y y - a'y + 1/2 u'R u - b'u`` with ``y_0[:n] = 0`` (the
    fixed initial state), from :func:`_factor`'s output; ``a: [T+1, ny]``, ``b: [T, m]``;
    writes ``dy: [T+1, ny]``, ``du: [T, m]``."""
    T, m = b.shape
    ny = a.shape[1]
    kk = np.empty((T, m))
    v = a[T].copy()
    w = np.empty(ny)
    for t in range(T - 1, -1, -1):
        Lt = L[t]
        for i in range(m):  # k = Quu^-1 (b + Bh' v)
            acc = b[t, i]
            for p in range(n):
                acc += B[p, i] * v[p]
            kk[t, i] = acc
        _cho_solve(Lt, kk[t])
        for j in range(ny):  # v = a + Ah' v - Quy' k
            acc = a[t, j]
            if j < n:
                for p in range(n):
                    acc += A[p, j] * v[p]
            else:
                acc += v[j]
            for p in range(m):
                acc -= Quy[t, p, j] * kk[t, p]
            w[j] = acc
        v[:] = w
    dy[0, :] = 0.0
    for j in range(n, ny):
        dy[0, j] = v[j] / V0[j, j]
    for t in range(T):
        for i in range(m):
            acc = kk[t, i]
            for j in range(ny):
                acc += K[t, i, j] * dy[t, j]
            du[t, i] = acc
        _step(A, B, dy[t], du[t], dy[t + 1])
        for i in range(n, ny):
            dy[t + 1, i] = dy[t, i]


@njit(cache=True, fastmath=FAST)
def _hessians(Q, R, G, cones, MtM, v, z, sa, sb, seta, Y, Rd):
    """Stage Hessians of the Newton system in place: ``Y: [T+1, ny, ny]`` on ``(x_t, mu)`` (``s_t``
    eliminated) and ``Rd: [T, m, m]`` on ``u_t``; ``Sigma = W^-1 W^-T`` is ``z / v`` on the linear
    rows and ``(2 wh wh' - J) / eta^2``, ``wh = (a, -b)``, on a cone (``MtM: [nc, n, n]`` holds
    each cone's ``M_c' M_c``)."""
    v_hi, v_lo, v_s, v_k, _ = v
    z_hi, z_lo, z_s, z_k, _ = z
    node, e, _, M, _ = cones
    T1 = Y.shape[0]
    n = Q.shape[0]
    k = M.shape[1]
    mb = np.empty(n)
    for t in range(T1):
        Y[t] = 0.0
        for i in range(n):
            for j in range(n):
                Y[t, i, j] = Q[i, j]
        for j in range(G.shape[1]):
            ss, sk = z_s[t, j] / v_s[t, j], z_k[t, j] / v_k[t, j]
            w = ss * sk / (ss + sk)
            for i in range(n):
                for p in range(n):
                    Y[t, i, p] += w * G[t, j, i] * G[t, j, p]
    for c in range(node.shape[0]):
        t = node[c]
        a, e2 = sa[c], 1.0 / (seta[c] * seta[c])
        for i in range(n):
            acc = 0.0
            for r in range(k):
                acc += M[c, r, i] * sb[c, r]
            mb[i] = acc
        for i in range(n):
            for p in range(n):
                Y[t, i, p] += e2 * (2.0 * mb[i] * mb[p] + MtM[c, i, p])
        if e[c] != 0.0:
            for i in range(n):
                Y[t, i, n] += -2.0 * a * e2 * e[c] * mb[i]
                Y[t, n, i] = Y[t, i, n]
            Y[t, n, n] += (2.0 * a * a - 1.0) * e2 * e[c] * e[c]
    for t in range(Rd.shape[0]):
        for i in range(R.shape[0]):
            for j in range(R.shape[0]):
                Rd[t, i, j] = R[i, j]
            Rd[t, i, i] += z_hi[t, i] / v_hi[t, i] + z_lo[t, i] / v_lo[t, i]


# ---------------------------------------------------------------- the method
@njit(cache=True)
def _targets(v, z, dv, dz, rz, sa, sb, seta, sdet, sm, corrector, tt, zh):
    """``t = lam \\ r_c`` per cone (``r_c = -lam o lam`` for the predictor; minus the affine
    second-order term plus ``sm e`` for the corrector) and ``zh = z + W^-1 t + Sigma r_z``
    (``rz: [nc, k+1]`` the cones' primal residual ``v - (h - G w)``), in place."""
    for c in range(4):  # the linear rows: lam = sqrt(v z), W^-1 = sqrt(z / v)
        vc, zc, tc, hc = v[c], z[c], tt[c], zh[c]
        for i in range(vc.shape[0]):
            for j in range(vc.shape[1]):
                lam = np.sqrt(vc[i, j] * zc[i, j])
                r = -lam * lam
                if corrector:
                    r += sm - dv[c][i, j] * dz[c][i, j]
                tc[i, j] = r / lam
                hc[i, j] = zc[i, j] + tc[i, j] * np.sqrt(zc[i, j] / vc[i, j])
    vc, zc, tc, hc = v[4], z[4], tt[4], zh[4]
    d = vc.shape[1]
    lam, x1, x2, rc = np.empty(d), np.empty(d), np.empty(d), np.empty(d)
    for t in range(vc.shape[0]):
        a, b, eta = sa[t], sb[t], seta[t]
        _soc_apply(a, b, eta, zc[t], False, lam)
        # rc = -lam o lam (- (W^-T dv_a) o (W dz_a) + sm e)
        rc[0] = 0.0
        for i in range(d):
            rc[0] -= lam[i] * lam[i]
        for i in range(1, d):
            rc[i] = -2.0 * lam[0] * lam[i]
        if corrector:
            _soc_apply(a, b, eta, dv[4][t], True, x1)
            _soc_apply(a, b, eta, dz[4][t], False, x2)
            for i in range(d):
                rc[0] -= x1[i] * x2[i]
            for i in range(1, d):
                rc[i] -= x1[0] * x2[i] + x2[0] * x1[i]
            rc[0] += sm
        # t = lam \ rc (lam o t = rc)
        det = sdet[t]
        dot = 0.0
        for i in range(1, d):
            dot += lam[i] * rc[i]
        tc[t, 0] = (lam[0] * rc[0] - dot) / det
        for i in range(1, d):
            tc[t, i] = (rc[i] - tc[t, 0] * lam[i]) / lam[0]
        rc[:] = tc[t]
        _soc_apply(a, b, eta, rz[t], True, x2)  # W^-1 (t + W^-T r_z), W symmetric
        for i in range(d):
            rc[i] += x2[i]
        _soc_apply(a, b, eta, rc, True, x1)
        for i in range(d):
            hc[t, i] = zc[t, i] + x1[i]


@njit(cache=True)
def _direction(newton, tt, zh, dU, dS, dX, dv, dz):
    """Newton direction for the targets ``tt``, ``zh`` (:func:`_targets`): the primal step
    ``dU: [T, m]``, ``dS: [T+1, q]``, ``dX: [T+1, ny]`` (``dX[:, n]`` is ``d mu``) by the
    Riccati recursion, the slack steps ``dv = -G dw`` (minus the cones' residual ``rz``) and the
    dual steps ``dz = -Sigma dv + W^-1 t``, all in place; returns the largest step to the cones'
    boundary. ``newton``: ``(A, B, K, L, Quy, V0, G, cones, penalty, gx, gu, c_mu, v, z, sa, sb,
    seta, rz)``, the data of this iteration's Newton systems."""
    A, B, K, L, Quy, V0, G, cones, penalty, gx, gu, c_mu, v, z, sa, sb, seta, rz = newton
    T1, ny = dX.shape
    T, m = dU.shape
    n = gx.shape[1]
    nq = G.shape[1]
    node, e, _, M, _ = cones
    k = M.shape[1]
    v_hi, v_lo, v_s, v_k, v_c = v
    z_hi, z_lo, z_s, z_k, z_c = z
    # linear terms a (on x, mu), b (on u), cs (on s): -grad f - G' zh
    a = np.zeros((T1, ny))
    cs = np.empty((T1, nq))
    for t in range(T1):
        for i in range(n):
            a[t, i] = -gx[t, i]
        for j in range(nq):
            ss, sk = z_s[t, j] / v_s[t, j], z_k[t, j] / v_k[t, j]
            cs[t, j] = -penalty + zh[2][t, j] + zh[3][t, j]
            f = sk * cs[t, j] / (ss + sk) - zh[3][t, j]  # s_t eliminated
            for i in range(n):
                a[t, i] += f * G[t, j, i]
    for c in range(node.shape[0]):
        t = node[c]
        for i in range(n):
            for r in range(k):
                a[t, i] += M[c, r, i] * zh[4][c, r + 1]
        if e[c] != 0.0:
            a[t, n] += e[c] * zh[4][c, 0]
    if ny > n:
        a[0, n] -= c_mu
    b = np.empty((T, m))
    for t in range(T):
        for j in range(m):
            b[t, j] = -gu[t, j] - zh[0][t, j] + zh[1][t, j]
    _riccati_solve(A, B, K, L, Quy, V0, a, b, n, dX, dU)
    for t in range(T1):
        for j in range(nq):
            ss, sk = z_s[t, j] / v_s[t, j], z_k[t, j] / v_k[t, j]
            gdx = 0.0
            for i in range(n):
                gdx += G[t, j, i] * dX[t, i]
            dS[t, j] = (cs[t, j] + sk * gdx) / (ss + sk)
            dv[2][t, j] = dS[t, j]
            dv[3][t, j] = dS[t, j] - gdx
    for t in range(T):
        for j in range(m):
            dv[0][t, j] = -dU[t, j]
            dv[1][t, j] = dU[t, j]
    alpha = np.inf
    for c in range(4):
        vc, zc, dvc, dzc = v[c], z[c], dv[c], dz[c]
        for i in range(vc.shape[0]):
            for j in range(vc.shape[1]):
                dzc[i, j] = -zc[i, j] / vc[i, j] * dvc[i, j] + tt[c][i, j] * np.sqrt(
                    zc[i, j] / vc[i, j]
                )
        alpha = _linear_step(vc, dvc, alpha)
        alpha = _linear_step(zc, dzc, alpha)
    d = k + 1
    x1, x2 = np.empty(d), np.empty(d)
    for c in range(node.shape[0]):
        t = node[c]
        dv_c = dv[4][c]
        dv_c[0] = (e[c] * dX[t, n] if e[c] != 0.0 else 0.0) - rz[c, 0]
        for r in range(k):
            acc = -rz[c, r + 1]
            for i in range(n):
                acc += M[c, r, i] * dX[t, i]
            dv_c[r + 1] = acc
        # dz = W^-1 (t - W^-T dv)
        _soc_apply(sa[c], sb[c], seta[c], dv_c, True, x1)
        for i in range(d):
            x1[i] = tt[4][c, i] - x1[i]
        _soc_apply(sa[c], sb[c], seta[c], x1, True, x2)
        dz[4][c] = x2
        alpha = min(alpha, _soc_step(v_c[c], dv_c), _soc_step(z_c[c], x2))
    return alpha


@njit(cache=True)
def _alloc(shapes):
    """One array per cone block (box upper, box lower, slack, node rows, SOC)."""
    return (
        np.empty(shapes[0]),
        np.empty(shapes[1]),
        np.empty(shapes[2]),
        np.empty(shapes[3]),
        np.empty(shapes[4]),
    )


@njit(cache=True)
def solve(A, B, x0, Q, q, R, lo, hi, penalty, G, g, has_mu, c_mu, cones, tol, max_iter):
    """Solve the stage-wise conic QP of the module docstring (callers use the typed
    :func:`planner.riccati.solve`, which runs the ahead-of-time build of this function).

    Parameters
    ----------
    A : ``[n, n]``; B : ``[n, m]``; x0 : ``[n]``.
    Q : ``[n, n]`` and q : ``[n]`` (every node), R : ``[m, m]`` (every step).
    lo, hi : ``[T, m]`` box bounds, ``lo < hi``.
    penalty : the slack penalty ``lambda3`` (``> 0``).
    G : ``[T+1, q, n]``, g : ``[T+1, q]``: node rows ``G_t x_t + g_t <= s_t``.
    has_mu : whether ``mu`` is present; c_mu : its weight.
    cones : ``(node, e, top, M, m0)``, the second-order cones ``||M_c x_t + m0_c|| <= e_c mu +
        top_c`` at node ``t = node[c]``: ``node: [nc]`` (int), ``e: [nc]`` (0 without ``mu``),
        ``top: [nc]``, ``M: [nc, k, n]``, ``m0: [nc, k]``. A cone without ``mu`` that does not
        hold at the start (``u`` at the box centre) starts from a shifted slack, its primal
        residual driven to zero with the rest.
    tol : relative tolerance of the dual residual and the gap.
    max_iter : iteration cap.

    Returns
    -------
    X : ``[T+1, n]``, U : ``[T, m]``, S : ``[T+1, q]``, mu, the objective at them, status and
    the Newton steps taken.
    """
    T, m = lo.shape
    n = x0.shape[0]
    T1, nq = g.shape
    node, e, top, M, m0 = cones
    nc, k = M.shape[0], M.shape[1]
    ny = n + (1 if has_mu else 0)
    MtM = np.empty((nc, n, n))
    for c in range(nc):
        MtM[c] = M[c].T @ M[c]
    # the start: u at the box centre, s and mu above their rows
    U = 0.5 * (lo + hi)
    X = np.empty((T1, n))
    _simulate(A, B, x0, U, X)
    S = np.empty((T1, nq))
    for t in range(T1):
        for j in range(nq):
            acc = g[t, j]
            for i in range(n):
                acc += G[t, j, i] * X[t, i]
            S[t, j] = max(acc, 0.0) + S_START
    mu_min = 0.0 if not np.any(e > 0.0) else -np.inf  # mu strictly above its cones
    for c in range(nc):
        if e[c] > 0.0:
            r = M[c] @ X[node[c]] + m0[c]
            mu_min = max(mu_min, (np.sqrt(np.sum(r * r)) - top[c]) / e[c])
    floor = max(np.abs(top).max(), 1e-9) if nc else 1e-9  # mu_min near 0: the cones' own size
    mu = mu_min + MU_START * max(abs(mu_min), floor) if has_mu else 0.0
    shapes = ((T, m), (T, m), (T1, nq), (T1, nq), (nc, k + 1))
    v, z, dv, dz = _alloc(shapes), _alloc(shapes), _alloc(shapes), _alloc(shapes)
    tt, zh, dva, dza = _alloc(shapes), _alloc(shapes), _alloc(shapes), _alloc(shapes)
    v_exact = np.empty((nc, k + 1))  # the cones' h - G w; v[4] is their iterate
    _slacks(X, U, S, mu, lo, hi, G, g, cones, v[0], v[1], v[2], v[3], v_exact)
    v[4][:] = v_exact
    for c in range(nc):  # a cone without mu that does not hold at the start: shifted inside
        norm = np.sqrt(np.sum(v_exact[c, 1:] ** 2))
        if e[c] == 0.0 and v_exact[c, 0] < (1.0 + S_START) * norm + 1e-12:
            v[4][c, 0] = (1.0 + S_START) * norm + max(S_START * abs(top[c]), 1e-12)
    rz = v[4] - v_exact
    _dual_start(penalty, c_mu, e, v[0], v[1], v[2], v[3], v[4], z)
    nu = 2 * T * m + 2 * T1 * nq + nc
    gx, gu, ru = np.empty((T1, n)), np.empty((T, m)), np.empty((T, m))
    sa, sb, seta, sdet = np.empty(nc), np.empty((nc, k)), np.empty(nc), np.empty(nc)
    Y, Rd = np.empty((T1, ny, ny)), np.empty((T, m, m))
    K, L, Quy = np.empty((T, m, ny)), np.zeros((T, m, m)), np.empty((T, m, ny))
    dU, dS, dX = np.empty((T, m)), np.empty((T1, nq)), np.empty((T1, ny))
    status, iterations, obj = ITERATION_CAP, 0, 0.0
    for it in range(max_iter + 1):  # it Newton steps taken; the last pass only checks
        iterations = it
        rmu = c_mu + _dual_residual(
            A, B, Q, q, R, G, cones, X, U, z[0], z[1], z[3], z[4], gx, gu, ru
        )
        obj = penalty * np.sum(S) + c_mu * mu
        for t in range(T1):
            for i in range(n):
                obj += 0.5 * X[t, i] * (gx[t, i] + q[i])
        for t in range(T):
            for i in range(m):
                obj += 0.5 * U[t, i] * gu[t, i]
        rs = np.abs(penalty - z[2] - z[3]).max() if nq else 0.0
        scale = max(1.0, np.abs(gx[1:]).max(), np.abs(gu).max(), penalty, abs(c_mu))
        res = max(np.abs(ru).max(), rs, abs(rmu) if has_mu else 0.0) / scale
        if nc:  # the cones' primal residual, relative to their data
            res = max(res, np.abs(rz).max() / max(1.0, np.abs(top).max(), np.abs(m0).max()))
        gap = 0.0
        for c in range(5):
            gap += np.sum(v[c] * z[c])
        if not (np.isfinite(res) and np.isfinite(gap)):
            status = NUMERICAL
            break
        if res <= tol and gap <= tol * max(1.0, abs(obj)):
            status = OPTIMAL
            break
        if it == max_iter:
            break
        for t in range(nc):
            sa[t], seta[t], sdet[t] = _soc_scaling(v[4][t], z[4][t], sb[t])
        _hessians(Q, R, G, cones, MtM, v, z, sa, sb, seta, Y, Rd)
        V0, ok = _factor(A, B, Y, Rd, n, K, L, Quy)
        if not ok or (has_mu and not V0[n, n] > 0.0):
            status = NUMERICAL
            break
        newton = (A, B, K, L, Quy, V0, G, cones, penalty, gx, gu, c_mu, v, z, sa, sb, seta, rz)
        _targets(v, z, dva, dza, rz, sa, sb, seta, sdet, 0.0, False, tt, zh)
        alpha = _direction(newton, tt, zh, dU, dS, dX, dva, dza)
        sigma = (1.0 - min(1.0, alpha)) ** 3
        _targets(v, z, dva, dza, rz, sa, sb, seta, sdet, sigma * gap / nu, True, tt, zh)
        alpha = _direction(newton, tt, zh, dU, dS, dX, dv, dz)
        step = min(1.0, STEP * alpha)
        U += step * dU
        S += step * dS
        if has_mu:
            mu += step * dX[0, n]
        _simulate(A, B, x0, U, X)
        for c in range(5):
            z[c][:] += step * dz[c]
        v[4][:] += step * dv[4]
        _slacks(X, U, S, mu, lo, hi, G, g, cones, v[0], v[1], v[2], v[3], v_exact)
        rz = v[4] - v_exact
    return X, U, S, mu, obj, status, iterations
