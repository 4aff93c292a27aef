"""How far the rigid fit's output moves when its input does: the gain and the difference bound
that streamed-vs-offline comparisons use."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from gesture_jax import kinematics
from gesture_jax.bvh import Clip
from gesture_jax.rigid import ITERATIONS, _structure, fit

F32_UNIT_ROUNDOFF = 2.0**-24  # u: float32 rounds a real x to x (1 + e), |e| ≤ u


def sensitivity(
    skeleton: Clip,
    positions: np.ndarray,
    onto: Callable[[Clip], Clip] | None = None,
    *,
    probes: int = 4,
    step: float = 1e-3,
    seed: int = 0,
) -> float:
    """The fit's gain G (cm per cm): how far the forward kinematics of ``onto(fit(positions))``
    moves, at most, per cm that every input coordinate moves, measured on the fit itself: the
    largest ``max |ΔFK| / step`` over ``probes`` perturbations of all coordinates by ±``step``
    (random signs, ``seed``). Finite differences, since the analytic start is numpy; ``step``
    (1e-3 cm) is ~70 float32 spacings at 2 m, so the probes' own rounding is ~1 % of what they
    measure. The fit is continuous (fixed damping, no accept/reject), so G is finite."""
    onto = onto or (lambda clip: clip)
    p = np.asarray(positions, dtype=np.float64)
    fk = lambda q: kinematics.positions(onto(fit(skeleton, q)))
    base = fk(p)
    rng = np.random.default_rng(seed)
    return max(
        float(np.abs(fk(p + step * rng.choice([-1.0, 1.0], p.shape)) - base).max()) / step
        for _ in range(probes)
    )


def difference_bound(
    skeleton: Clip,
    gain: float,
    input_difference: float,
    scale: float,
    iterations: int = ITERATIONS,
) -> float:
    """Bound (cm) on ``max |FK(fit(a)) − FK(fit(b))|`` for two float32 fits (any padding, any
    batch) of inputs a, b with ``max |a − b| ≤ input_difference`` (cm) and coordinates within
    ``scale`` cm of the window's origin: ``G · (input_difference + iterations · c · u · scale)``,
    with ``c`` = the skeleton's levels + 1.

    First order in the perturbations. An input change δ moves the continuous fit's output by at
    most G δ (``gain``, :func:`sensitivity`). Each Levenberg–Marquardt iteration computes the
    nodes' positions through a chain of one rotation product per level of the skeleton (each
    rounded, relative error ≤ u) and subtracts the target (one more rounding): its residuals are
    those of exact arithmetic for targets moved by at most ``c · u · scale``, and the step it
    takes is that of those targets; ``iterations`` such steps add up to an input change of
    ``iterations · c · u · scale``, which moves the output by at most G times it.
    """
    c = len(_structure(skeleton).levels) + 1
    return gain * (input_difference + iterations * c * F32_UNIT_ROUNDOFF * scale)
