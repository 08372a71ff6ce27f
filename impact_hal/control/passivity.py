"""Passivity guard: an energy tank for variable stiffness (off by default; the paper's future work).

With a time-varying stiffness the spring potential V = 1/2 e^T K e changes by 1/2 e^T dK e
even when nothing moves: raising K at a large error injects energy, and pumping K up at large
errors and down at small ones (what a policy or a noisy force-drop signal can do) makes the
closed loop gain energy every cycle. The tank (after Ferraguti et al., "A tank-based approach
to impedance control with variable stiffness", ICRA 2013) routes that exchange through a
bounded store T:

- filled by the damping dissipation de^T D_trans de dt (energy the controller removes anyway),
  and by stiffness decreases (the spring energy they release), capped at `energy_max`;
- drained by stiffness changes that add energy, 1/2 e^T (K_new - K_old) e > 0; a change the
  tank cannot pay for is cut to what it can (`guard`): with an empty tank an increase is
  refused and k_st is held.

So controller-injected energy never exceeds what the controller dissipated plus T(0), and the
stored potential energy stays bounded. The guard sees only the translational, directional
part, which is the only part that varies: K_trans = k_min I + (k_st - k_min) p p^T, so
e^T dK e = (k_new - k_min)(p_new . e)^2 - (k_old - k_min)(p_old . e)^2, which also covers the
energy a change of direction p moves.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from impact_hal.control import _kernel as kern

__all__ = ["EnergyTank"]


class EnergyTank:
    """A bounded energy store that pays for stiffness changes. Energies in J.

    The numbers live in a small float64 array (layout `_kernel.TANK_*`); a law that uses the tank
    `bind`s it into the law's own state array, so the compiled tick updates the same numbers.
    """

    def __init__(self, energy_max: float = 2.0, energy_init: float | None = None) -> None:
        if not energy_max > 0.0:
            raise ValueError(f"energy_max must be > 0, got {energy_max}")
        init = float(energy_max) if energy_init is None else float(energy_init)
        if not 0.0 <= init <= energy_max:
            raise ValueError("energy_init must be within [0, energy_max]")
        self._s = np.zeros(kern.TANK_SIZE)
        self._o = 0
        self._s[kern.TANK_MAX] = energy_max
        self._s[kern.TANK_INIT] = init
        self.reset()

    def bind(self, array: np.ndarray, offset: int) -> None:
        """Move the tank's state into `array[offset:offset + 4]` (a law's state), keeping its values."""
        array[offset : offset + kern.TANK_SIZE] = self._s[self._o : self._o + kern.TANK_SIZE]
        self._s, self._o = array, offset

    @property
    def energy_max(self) -> float:
        return float(self._s[self._o + kern.TANK_MAX])

    @property
    def energy_init(self) -> float:
        return float(self._s[self._o + kern.TANK_INIT])

    @property
    def energy(self) -> float:
        return float(self._s[self._o + kern.TANK_ENERGY])

    @energy.setter
    def energy(self, value: float) -> None:
        self._s[self._o + kern.TANK_ENERGY] = value

    @property
    def refused(self) -> int:
        """Ticks on which a stiffness change was cut."""
        return int(self._s[self._o + kern.TANK_REFUSED])

    def reset(self) -> None:
        self._s[self._o + kern.TANK_ENERGY] = self._s[self._o + kern.TANK_INIT]
        self._s[self._o + kern.TANK_REFUSED] = 0.0

    def guard(
        self,
        k_old: float,
        p_old: Sequence[float],
        k_new: float,
        p_new: Sequence[float],
        k_min: float,
        e: Sequence[float],
    ) -> float:
        """The k_st to apply instead of `k_new`: the largest <= k_new the tank can pay for."""
        return kern.tank_guard(
            self._s,
            self._o,
            float(k_old),
            float(p_old[0]),
            float(p_old[1]),
            float(p_old[2]),
            float(k_new),
            float(p_new[0]),
            float(p_new[1]),
            float(p_new[2]),
            float(k_min),
            float(e[0]),
            float(e[1]),
            float(e[2]),
        )

    def dissipate(self, d_par: float, d_perp: float, p: Sequence[float], de: Sequence[float], dt: float) -> None:
        """Add the power dissipated by D_trans = d_perp I + (d_par - d_perp) p p^T over `dt`."""
        kern.tank_dissipate(
            self._s,
            self._o,
            float(d_par),
            float(d_perp),
            float(p[0]),
            float(p[1]),
            float(p[2]),
            float(de[0]),
            float(de[1]),
            float(de[2]),
            float(dt),
        )
