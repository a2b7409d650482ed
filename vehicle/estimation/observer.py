"""Ocean-current state observer (thesis §4.4, (4.52)–(4.58); docs/model.md §observer).

Where it sits: in the vehicle process, after the MHE (``vehicle/estimation/mhe.py``). At every estimator
sample it takes the position p (the MHE's estimate, or the raw measurement), the heading ψ and the
surge speed relative to the water u_r (speed sensor, or the outer loop's command when the speed
sensors are suppressed) and returns the current estimate v̂_c in {I}, which feeds the MHE's model
(4.49) and the outer loop's prediction model (4.24) and reference law (4.15).

Continuous observer (Aguiar & Pascoal 2007, thesis (4.53)–(4.54)), kinematics (4.52)
ṗ = R(ψ) v_r + v_c with v_r = (u_r, 0) (no sway sensor: sway is neglected)::

    p̂̇   = R(ψ) v_r + v̂_c + K_p (p − p̂)                                           (4.53)
    v̂̇_c = K_c (p − p̂)                                                           (4.54)

Error dynamics. With p̃ = p − p̂ (4.55), ṽ_c = v_c − v̂_c (4.56) and a constant current, subtracting
(4.53)–(4.54) from (4.52) gives, independently per axis j ∈ {x, y} (K_p, K_c diagonal)::

    p̃̇_j  = −k_p,j p̃_j + ṽ_c,j                                                    (4.57)
    ṽ̇_c,j = −k_c,j p̃_j                                                          (4.58)

i.e. ė = A_j e with A_j = [[−k_p, 1], [−k_c, 0]], characteristic polynomial s² + k_p s + k_c:
stable for k_p, k_c > 0, natural frequency √k_c and damping k_p / (2√k_c). Table B1's
K_p = K_c = I gives ω_n = 1 rad/s, ζ = 0.5, poles −0.5 ± 0.866j: a 0.2 m/s current error falls
below 0.02 m/s in about 4.5 s (``tests/test_observer.py``).

Discretisation (exact for piecewise-linear motion). The observer is linear time-invariant in its
state x_j = (p̂_j, v̂_c,j) with inputs p_j(t) and d_j = (R(ψ) v_r)_j:
ẋ = A x + b_p p + b_d d, b_p = (k_p, k_c), b_d = (1, 0). Over a step t_k → t_k + T the measured
position is interpolated linearly between its two samples (first-order hold) and d is held at its
mid-interval value d = R(ψ_mid)(u_r, 0), ψ_mid = (ψ_k + ψ_{k+1})/2 (on the same 2π branch). Then::

    x_{k+1} = Φ x_k + Γ₀ (b_p p_k + b_d d) + Γ₁ b_p (p_{k+1} − p_k)/T,
    Φ = e^{A T},  Γ₀ = ∫₀^T e^{A(T−s)} ds,  Γ₁ = ∫₀^T e^{A(T−s)} s ds,

computed once per step length as one 6×6 matrix exponential (Van Loan). This is the exact solution
of (4.53)–(4.54) whenever the vehicle's ground velocity is constant over the step, so the sampled
error obeys e_{k+1} = e^{A T} e_k, the exact sampled (4.57)–(4.58), with no discretisation error and
no stability limit on T; on turns the error is O((rT)²) per step (the mid-heading chord).

Noise. The transfer from position noise to v̂_c is k_c s / (s² + k_p s + k_c); for white noise of
variance σ² sampled every T its H2 norm gives std(v̂_c) ≈ σ √(T k_c² / (2 k_p)): 0.071 m/s for
Table B1's gains at scenario 4's σ² = 0.1 m², T = 0.1 s (checked in the tests). The sway, which
v_r = (u_r, 0) ignores, and, with commands as u_r, the inner loop's lag u − u_d, both leak into v̂_c.

Decisions and findings (closed loop: Mares on a R = 35 m circle, FLC on the MHE + observer
estimates, 0.2 m/s current, scenario-4 noise, 4 seeds; ``bench/bench_mhe_core.py --accuracy``):

- **Position input.** The thesis feeds the MHE's estimate. That estimate was computed with v̂_c in
  its model (4.49), so a current error moves it along with the observer's own prediction and the
  innovation p − p̂ loses the current's signature: in a 1-D model where the MHE integrates the
  speeds over an effective window of N_eff samples, the MHE error is ≈ −(T N_eff / 2) ṽ_c and the
  error matrix becomes [[−k_p, 1 + β k_p], [−k_c, β k_c]], β = T N_eff / 2, unstable once β > k_p/k_c
  (an arrival cost makes N_eff large). Measured (commands, t_s = 0.1 s, N = 10): current error
  0.29–0.36 m/s RMS per axis MHE-fed against 0.14–0.16 m/s measurement-fed; with the arrival cost
  0.6 m/s, and at t_s = 0.2 s, N = 5 divergence (4 m/s). Default: the raw measurement.
- **Gains.** Table B1's K_p = K_c = I (ω_n = 1 rad/s, ζ = 0.5, below 10 % in 4.8 s) are the default,
  as the thesis has them, but with them the current estimate is noisier than the current
  (0.14–0.27 m/s RMS) and one run in four lost its virtual target (the FLC's loop fell into a
  bang-bang oscillation, 13 m behind). K_c = 0.25 (ω_n = 0.5 rad/s, ζ = 1, below 10 % in 7.8 s, 4×
  less noise std) gave 0.08–0.10 m/s, no lost run, and MHE position RMSEs 0.28–0.45× raw
  (``kc = [0.25, 0.25]`` in the scenario).
"""

from __future__ import annotations

import math

import numpy as np

from fleet.scenario.estimation import ObserverConfig


def _expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series (small dense matrices)."""
    norm = float(np.max(np.sum(np.abs(m), axis=1)))
    squarings = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    a = m / (2.0**squarings)
    out = np.eye(m.shape[0])
    term = np.eye(m.shape[0])
    for k in range(1, 20):  # ‖a‖ ≤ 0.5: the remainder is below 0.5²⁰/20! ≈ 4e-25
        term = term @ a / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def error_matrix(kp: float, kc: float) -> np.ndarray:
    """A of the error dynamics (4.57)–(4.58) of one axis, e = (p̃, ṽ_c)."""
    return np.array([[-kp, 1.0], [-kc, 0.0]])


def transition(kp: float, kc: float, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Φ, Γ₀, Γ₁) of one axis for a step of ``dt_s`` (see the module docstring)."""
    a = error_matrix(kp, kc)
    big = np.zeros((6, 6))
    big[0:2, 0:2] = a
    big[0:2, 2:4] = np.eye(2)
    big[2:4, 4:6] = np.eye(2)
    e = _expm(big * dt_s)
    return e[0:2, 0:2], e[0:2, 2:4], e[0:2, 4:6]


class CurrentObserver:
    """Observer (4.53)–(4.54): ``step(p, ψ, u_r, T) -> (v̂_cx, v̂_cy)`` [m/s] in {I}.

    Args:
        cfg: the scenario's ``[vehicles.observer]`` section (K_p, K_c diagonals, v̂_c(0)).
        p0: the position measured at the first sample [m].
        dt_s: the nominal step [s]; its matrices are precomputed (other step lengths are computed
            on first use and cached).
        p_hat0: the initial estimate p̂(0) [m]; p0 by default. v̂_c(0) is ``cfg.c0_mps``.

    Call :meth:`step` at each estimator sample with the *new* sample: p [m] and ψ [rad] measured or
    estimated now, and u_r [m/s], the surge speed relative to the water over the interval that
    just ended (same convention as the MHE's u_M). Attributes: :attr:`p_hat` [m] and
    :attr:`c_hat` [m/s] after the step.
    """

    def __init__(
        self,
        cfg: ObserverConfig,
        *,
        p0: tuple[float, float] | np.ndarray,
        dt_s: float,
        p_hat0: tuple[float, float] | np.ndarray | None = None,
    ) -> None:
        cfg.validate()
        self.cfg = cfg
        self._kp = np.asarray(cfg.kp, dtype=float)
        self._kc = np.asarray(cfg.kc, dtype=float)
        p = np.asarray(p0, dtype=float).reshape(-1)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"p0 must be 2 finite numbers (x, y), got {p0!r}")
        p_hat = p if p_hat0 is None else np.asarray(p_hat0, dtype=float).reshape(-1)
        if p_hat.shape != (2,) or not np.all(np.isfinite(p_hat)):
            raise ValueError(f"p_hat0 must be 2 finite numbers (x, y), got {p_hat0!r}")
        self.p_hat = p_hat.copy()
        self.c_hat = np.asarray(cfg.c0_mps, dtype=float).copy()
        self._p_prev = p.copy()
        self._psi_prev: float | None = None
        self._cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._matrices(dt_s)

    def _matrices(self, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-axis (Φ, Γ₀, Γ₁) stacked as arrays of shape (2, 2, 2), cached by step length."""
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be a positive finite step [s], got {dt_s!r}")
        key = round(dt_s, 12)
        hit = self._cache.get(key)
        if hit is None:
            mats = [transition(float(self._kp[j]), float(self._kc[j]), dt_s) for j in range(2)]
            hit = (np.stack([m[0] for m in mats]), np.stack([m[1] for m in mats]), np.stack([m[2] for m in mats]))
            if len(self._cache) < 64:
                self._cache[key] = hit
        return hit

    def step(self, p_xy: tuple[float, float] | np.ndarray, psi: float, u_r: float, dt_s: float) -> tuple[float, float]:
        """Advance the observer by ``dt_s`` to the new sample; returns v̂_c = (v̂_cx, v̂_cy) [m/s]."""
        p_new = np.asarray(p_xy, dtype=float).reshape(-1)
        if p_new.shape != (2,) or not np.all(np.isfinite(p_new)):
            raise ValueError(f"p_xy must be 2 finite numbers (x, y), got {p_xy!r}")
        if not (math.isfinite(psi) and math.isfinite(u_r)):
            raise ValueError(f"psi and u_r must be finite, got {psi!r}, {u_r!r}")
        phi, gam0, gam1 = self._matrices(dt_s)
        if self._psi_prev is None:
            psi_mid = psi
        else:  # mid-interval heading on the branch of the new one
            dpsi = math.remainder(psi - self._psi_prev, 2.0 * math.pi)
            psi_mid = psi - 0.5 * dpsi
        d = u_r * np.array([math.cos(psi_mid), math.sin(psi_mid)])  # R(ψ) v_r, v_r = (u_r, 0)
        slope = (p_new - self._p_prev) / dt_s  # first-order hold of p
        for j in range(2):
            x = np.array([self.p_hat[j], self.c_hat[j]])
            b_p = np.array([self._kp[j], self._kc[j]])
            w0 = b_p * self._p_prev[j] + np.array([d[j], 0.0])
            x = phi[j] @ x + gam0[j] @ w0 + gam1[j] @ (b_p * slope[j])
            self.p_hat[j], self.c_hat[j] = x[0], x[1]
        self._p_prev = p_new
        self._psi_prev = psi
        return float(self.c_hat[0]), float(self.c_hat[1])
