"""The certificate's weighted separation SDP (planner.certificate, steps 1-5), built for Clarabel.

Problem and notation. Nodes ``t = 1..k`` with blocks ``B_t: [p, n]``, caps ``c_t >= 0``, costs
``a_t``, envelope terms ``G_t: [n]`` and ``H_t: [n, n]`` (zero for form (b)) and a sphere radius
``eps``. Over weights ``theta: [k]``, multipliers ``R_t: [p, n]``, ``mu`` and ``gamma``::

    maximize gamma  s.t.  0 <= lo_t <= theta_t <= 1,
        [[c_t theta_t I_p, R_t], [R_t', c_t theta_t I_n]] >= 0        (||R_t||_2 <= c_t theta_t)
        [[K/eps - H(theta) - mu I, -G(theta)/2], [-G(theta)'/2, mu eps^2 - a' theta - gamma]] >= 0

with ``K = sym(sum_t B_t' R_t)``, ``H(theta) = sum_t theta_t H_t``, ``G(theta) = sum_t theta_t
G_t``. Every constraint is linear in ``(theta, R, mu, gamma)``, so this is one SDP. It is passed
to Clarabel as ``A z + s = b``, ``s`` in nonnegative and PSD-triangle cones (upper triangle,
column-major, off-diagonals scaled by ``sqrt 2``), built in numpy: no modelling layer to compile
(cvxpy spent 1.9 s compiling the 150-node problem for a 1.2 s solve). The LMI is passed as
``T' L T`` with ``T`` diagonal and invertible (the same constraint), which balances the state's
units (positions against velocities 300 times larger in ``C A^t``). The answer is only a
candidate: :mod:`planner.certificate` projects it onto the constraints and recomputes the bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

SQRT2 = float(np.sqrt(2.0))


def _svec_rows(d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row, column and scale of each PSD-triangle entry of a ``d x d`` matrix (Clarabel order)."""
    i, j = np.triu_indices(d)
    order = np.lexsort((i, j))  # column-major upper triangle
    i, j = i[order], j[order]
    return i, j, np.where(i == j, 1.0, SQRT2)


@dataclass(frozen=True)
class NodeTerms:
    """The per-node data of the SDP (module docstring) and of the bound it certifies.

    Attributes
    ----------
    B : ``[k, p, n]`` the blocks ``C Phi_t``.
    caps : ``[k]`` the caps ``c_t``.
    costs : ``[k]`` the costs ``a_t``.
    G : ``[k, n]``, H : ``[k, n, n]`` the envelope terms, or ``None`` (zero, form (b)).
    """

    B: np.ndarray
    caps: np.ndarray
    costs: np.ndarray
    G: np.ndarray | None = None
    H: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("B", "caps", "costs"):  # float arrays, whatever the caller passed
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float))

    def subset(self, nodes: np.ndarray) -> NodeTerms:
        """The terms of the nodes ``nodes: [k']`` (indices)."""
        G = None if self.G is None else self.G[nodes]
        H = None if self.H is None else self.H[nodes]
        return NodeTerms(self.B[nodes], self.caps[nodes], self.costs[nodes], G, H)


def weighted_separation_sdp(
    terms: NodeTerms, eps: float, lower: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, str]:
    """Solve the weighted separation SDP of the module docstring.

    Parameters
    ----------
    terms : the nodes' blocks, caps (``>= 0``), costs and envelope terms.
    eps : sphere radius.
    lower : ``[k]`` lower bounds on ``theta`` (default 0).

    Returns
    -------
    ``(theta: [k], R: [k, p, n], status)``: the solver's (unprojected) answer and its status.

    Raises
    ------
    RuntimeError
        When the solver returns no finite answer.
    """
    B, caps, costs, G, H = terms.B, terms.caps, terms.costs, terms.G, terms.H
    k, p, n = B.shape
    q = p + n
    nR = k * p * n
    nz = k + nR + 2  # theta, R (row-major [k, p, n]), mu, gamma
    i_mu, i_gam = k + nR, k + nR + 1
    lo = np.zeros(k) if lower is None else np.asarray(lower, dtype=float)
    rows, cols, vals, b = [], [], [], []
    # 0 <= theta - lo and 0 <= 1 - theta (nonnegative cone: s = b - A z >= 0).
    rows += [np.arange(k), np.arange(k, 2 * k)]
    cols += [np.arange(k), np.arange(k)]
    vals += [-np.ones(k), np.ones(k)]
    b += [-lo, np.ones(k)]
    r0 = 2 * k
    # Per node [[c theta I_p, R], [R', c theta I_q]] >= 0.
    si, sj, sc = _svec_rows(q)
    m_node = si.size
    diag = np.flatnonzero(si == sj)
    off = np.flatnonzero((si < p) & (sj >= p))  # the R block (upper right)
    Rcol = si[off] * n + (sj[off] - p)  # index into R_t (row-major p x n)
    t = np.arange(k)
    rows.append((r0 + t[:, None] * m_node + diag[None]).ravel())
    cols.append(np.repeat(t, diag.size))
    vals.append(-np.repeat(np.asarray(caps, dtype=float), diag.size))
    rows.append((r0 + t[:, None] * m_node + off[None]).ravel())
    cols.append((k + t[:, None] * p * n + Rcol[None]).ravel())
    vals.append(np.full(k * off.size, -SQRT2))
    b.append(np.zeros(k * m_node))
    r1 = r0 + k * m_node
    # The S-lemma LMI, (n + 1) x (n + 1): L(z) = sum_v z_v L_v (no constant part).
    d = n + 1
    Lv = np.zeros((nz, d, d))
    # K/eps: coefficient of R_t[a, j] in K_il is (B_t[a, i] delta_jl + B_t[a, l] delta_ij) / 2.
    E = np.eye(n)
    coef = 0.5 * (np.einsum("tai,jl->tajil", B, E) + np.einsum("tal,ij->tajil", B, E)) / eps
    Lv[k : k + nR, :n, :n] = coef.reshape(nR, n, n)
    if H is not None:
        Lv[:k, :n, :n] -= H
    if G is not None:
        Lv[:k, :n, n] -= 0.5 * G
        Lv[:k, n, :n] -= 0.5 * G
    Lv[:k, n, n] -= costs
    Lv[i_mu, :n, :n] -= np.eye(n)
    Lv[i_mu, n, n] = eps**2
    Lv[i_gam, n, n] = -1.0
    # Congruence T' L T with T = diag(1 / sqrt(scale_i), 1): the same constraint (T invertible),
    # with the diagonal's magnitudes balanced across the state's units (25 % fewer iterations).
    scale = np.einsum("vii->i", np.abs(Lv[:, :n, :n]))
    scale = np.maximum(scale / max(float(np.median(scale)), 1e-300), 1e-12)
    Tm = np.append(1.0 / np.sqrt(scale), 1.0)
    Lv = Lv * Tm[None, :, None] * Tm[None, None, :]
    li, lj, ls = _svec_rows(d)
    dense = -(Lv[:, li, lj] * ls[None]).T  # [m, nz]: s = -A z
    rr, cc = np.nonzero(dense)
    rows.append(r1 + rr)
    cols.append(cc)
    vals.append(dense[rr, cc])
    b.append(np.zeros(li.size))
    A = sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(r1 + li.size, nz),
    )
    cones = [clarabel.NonnegativeConeT(2 * k)]
    cones += [clarabel.PSDTriangleConeT(q) for _ in range(k)]
    cones.append(clarabel.PSDTriangleConeT(d))
    objective = np.zeros(nz)
    objective[i_gam] = -1.0
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    solver = clarabel.DefaultSolver(
        sp.csc_matrix((nz, nz)), objective, A, np.concatenate(b), cones, settings
    )
    result = solver.solve()
    x = np.asarray(result.x, dtype=float)
    if x.shape != (nz,) or not np.all(np.isfinite(x)):
        raise RuntimeError(f"certificate separation SDP: no answer (Clarabel {result.status})")
    return x[:k], x[k : k + nR].reshape(k, p, n), str(result.status)
