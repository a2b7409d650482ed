"""Noisy measurements of the true plant (docs/model.md#sensors) and seeded random streams.

Where it sits: the world process samples each vehicle's :class:`world.plant.Plant` at the
measurement instants and passes (η, ν_r) through that vehicle's :class:`Sensors`; the vehicle's
estimators (MHE (4.44)–(4.51), current observer (4.52)–(4.58)) receive z_η and z_ν.

Measurement model: z_η = η + n_η, z_ν = (u_r, r) + n_ν, with independent zero-mean Gaussian noise
per axis, variances σ² from :class:`SensorNoise` (scenario 4: σ_x² = σ_y² = 0.1 m², σ_ψ² = 0.01 rad²;
scenario 5 adds σ_u² = 0.1 (m/s)², σ_r² = 0.01 (rad/s)²).

Decisions:

- The speed sensor measures the surge speed **relative to the water** u_r (a DVL locked on the
  water / a log), which is what the current observer (4.52) needs as v_r; it equals u when there is
  no current. The second channel is the yaw rate r (a gyro: relative and ground yaw rates agree).
- ψ is measured as given (the plant's continuous heading plus noise); a consumer that wants it
  wrapped wraps it.
- Every call draws exactly 5 standard normals (x, y, ψ, u, r, in that order) and scales them by
  √σ², also for channels of zero variance (which are then exact). The random stream therefore does
  not depend on which channels are noisy: switching a channel's noise on or off leaves the noise of
  the other channels unchanged for the same seed.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import astuple, dataclass, fields

import numpy as np

_N_CHANNELS = 5  # x, y, ψ, u_r, r


@dataclass(frozen=True)
class SensorNoise:
    """Variances of the measurement noise (docs/model.md#plant); 0.0 means the channel is exact."""

    sigma2_x_m2: float = 0.0
    sigma2_y_m2: float = 0.0
    sigma2_psi_rad2: float = 0.0
    sigma2_u_m2ps2: float = 0.0
    sigma2_r_rad2ps2: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{f.name} must be a finite variance >= 0, got {value}")

    @property
    def std(self) -> np.ndarray:
        """Standard deviations (σ_x, σ_y, σ_ψ, σ_u, σ_r)."""
        return np.sqrt(np.array(astuple(self), dtype=float))


class Sensors:
    """Position/heading and speed/yaw-rate sensors of one vehicle, with a seeded noise stream."""

    def __init__(self, noise: SensorNoise, rng: np.random.Generator) -> None:
        self._noise = noise
        self._std = noise.std
        self._rng = rng

    @property
    def noise(self) -> SensorNoise:
        return self._noise

    def measure(
        self, eta: Sequence[float] | np.ndarray, nu_r: Sequence[float] | np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(z_η, z_ν): z_η = η + n_η (3,) [m, m, rad]; z_ν = (u_r, r) + n_ν (2,) [m/s, rad/s]."""
        eta_a = np.asarray(eta, dtype=float)
        nu_a = np.asarray(nu_r, dtype=float)
        if eta_a.shape != (3,):
            raise ValueError(f"eta must have shape (3,) = (x, y, psi), got {eta_a.shape}")
        if nu_a.shape != (3,):
            raise ValueError(f"nu_r must have shape (3,) = (u_r, v_r, r), got {nu_a.shape}")
        n = self._rng.standard_normal(_N_CHANNELS) * self._std
        z_eta = eta_a + n[0:3]
        z_nu = np.array([nu_a[0] + n[3], nu_a[2] + n[4]])
        return z_eta, z_nu


def _name_key(name: str) -> int:
    """Stable 64-bit key of a name (hashlib, not the salted built-in hash())."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:8], "little")


def rng_for(seed: int, *names: str) -> np.random.Generator:
    """An independent, reproducible random stream for (seed, *names).

    E.g. ``rng_for(run_seed, "sensors", "auv2")``. The names become the ``spawn_key`` of a
    :class:`numpy.random.SeedSequence` (one key per name, so order and boundaries matter);
    ``rng_for(seed)`` with no names is ``np.random.default_rng(seed)``.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    for name in names:
        if not isinstance(name, str):
            raise TypeError(f"stream names must be str, got {name!r}")
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=tuple(_name_key(n) for n in names))
    return np.random.default_rng(ss)
