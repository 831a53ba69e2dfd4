"""The reward building block of HumanoidBench: a smooth "is x within bounds" score in [0, 1].

``tolerance`` follows the semantics of dm_control's ``rewards.tolerance`` (which HumanoidBench
uses) so that reward values are comparable with published HumanoidBench returns, but it is
written from its definition here to avoid depending on dm_control (whose pinned releases clash
with the MuJoCo in this environment):

- inside ``bounds`` the score is exactly 1;
- outside, the distance to the nearest bound is measured in units of ``margin`` and fed to a
  decaying ``sigmoid`` that equals 1 at distance 0 and ``value_at_margin`` at distance 1.
"""

from __future__ import annotations

import numpy as np


def _gaussian(d: np.ndarray, value_at_margin: float) -> np.ndarray:
    # exp(-k d^2) with k chosen so that d = 1 gives value_at_margin; never reaches 0.
    if not 0.0 < value_at_margin < 1.0:
        raise ValueError(f"the gaussian sigmoid needs 0 < value_at_margin < 1, got {value_at_margin}")
    return np.power(value_at_margin, d * d)


def _linear(d: np.ndarray, value_at_margin: float) -> np.ndarray:
    # A straight line through (0, 1) and (1, value_at_margin), floored at 0 where it crosses zero.
    if not 0.0 <= value_at_margin < 1.0:
        raise ValueError(f"the linear sigmoid needs 0 <= value_at_margin < 1, got {value_at_margin}")
    return np.clip(1.0 - (1.0 - value_at_margin) * d, 0.0, 1.0)


def _quadratic(d: np.ndarray, value_at_margin: float) -> np.ndarray:
    # 1 - k d^2 with 1 - k = value_at_margin, floored at 0: flat near the bound, then a steep drop.
    if not 0.0 <= value_at_margin < 1.0:
        raise ValueError(f"the quadratic sigmoid needs 0 <= value_at_margin < 1, got {value_at_margin}")
    return np.clip(1.0 - (1.0 - value_at_margin) * d * d, 0.0, 1.0)


SIGMOIDS = {"gaussian": _gaussian, "linear": _linear, "quadratic": _quadratic}


def tolerance(
    x,
    bounds: tuple[float, float] = (0.0, 0.0),
    margin: float = 0.0,
    sigmoid: str = "gaussian",
    value_at_margin: float = 0.1,
):
    """Scores ``x`` (scalar or array, elementwise) by how close it is to ``[lower, upper]``.

    With ``margin == 0`` the score is a hard indicator of ``lower <= x <= upper``. Returns a
    float for scalar ``x``, else an array of x's shape.
    """
    lower, upper = bounds
    if lower > upper:
        raise ValueError(f"bounds must be (lower, upper) with lower <= upper, got {bounds}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    if sigmoid not in SIGMOIDS:
        raise ValueError(f"unknown sigmoid {sigmoid!r}; choose one of {sorted(SIGMOIDS)}")
    x = np.asarray(x, dtype=np.float64)
    inside = (x >= lower) & (x <= upper)
    if margin == 0:
        value = inside.astype(np.float64)
    else:
        # Distance to the violated bound; the value is ignored where x is inside (inf - inf
        # would give nan there for one-sided bounds, hence the errstate).
        with np.errstate(invalid="ignore"):
            distance = np.where(x < lower, lower - x, x - upper) / margin
        value = np.where(inside, 1.0, SIGMOIDS[sigmoid](np.where(inside, 0.0, distance), value_at_margin))
    return float(value) if value.ndim == 0 else value
