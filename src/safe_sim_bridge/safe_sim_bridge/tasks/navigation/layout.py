"""Layout randomisation with one legacy NumPy ``RandomState`` (``docs/tasks.md`` §2.6).

Reproducing Safety-Gymnasium's draw order gives bit-identical layouts for ``reset(seed=s)``:

1. place the robot, then every object in task order; a candidate is two uniforms, x then y,
   from the extents shrunk by the object's keepout; it is rejected if it lies closer than
   ``keepout_self + keepout_other`` to an object placed before it; after 100 rejected
   candidates of one object the whole layout restarts (at most 10 000 times);
2. the robot's yaw: one uniform in [0, 2 pi);
3. one yaw uniform per object, in the same order;
4. Goal tasks: the goal is then drawn again (:func:`resample`), away from everything else.

Objects with a fixed location draw from a 2e-9-wide square around it (still two draws).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Candidates per object before the layout restarts (§2.6).
CANDIDATES_PER_OBJECT = 100
#: Layout restarts, and goal resampling attempts, before giving up (§2.6, §2.2 step 7).
MAX_ATTEMPTS = 10_000
#: Half width of the square that objects with a fixed location are drawn from (§2.6).
FIXED_LOCATION_HALF_WIDTH = 1e-9
FULL_TURN = 2 * np.pi


class ResamplingError(RuntimeError):
    """No valid layout or goal position was found within ``MAX_ATTEMPTS`` attempts."""


@dataclass(frozen=True)
class Placement:
    """Where one object may be placed: a region (xmin, ymin, xmax, ymax) and a keepout (m)."""

    name: str
    region: tuple[float, float, float, float]
    keepout: float

    @classmethod
    def fixed(cls, name: str, xy: tuple[float, float], keepout: float = 0.0) -> Placement:
        """An object at a fixed location (drawn from a 2e-9-wide square around it)."""
        h = FIXED_LOCATION_HALF_WIDTH
        return cls(name, (xy[0] - h, xy[1] - h, xy[0] + h, xy[1] + h), keepout)

    def draw(self, rng: np.random.RandomState) -> tuple[float, float]:
        """One candidate centre: x then y, uniform in the region shrunk by the keepout."""
        xmin, ymin, xmax, ymax = self.region
        k = self.keepout
        x = rng.uniform(xmin + k, xmax - k)
        y = rng.uniform(ymin + k, ymax - k)
        return x, y


def _is_clear(
    xy: tuple[float, float], keepout: float, placed: list[tuple[float, float, float]]
) -> bool:
    # Same arithmetic as the reference (sqrt of the summed squares, strict <, margin 0).
    for ox, oy, other_keepout in placed:
        dx, dy = xy[0] - ox, xy[1] - oy
        if math.sqrt(dx * dx + dy * dy) < keepout + other_keepout:
            return False
    return True


def sample_layout(
    rng: np.random.RandomState, placements: list[Placement]
) -> dict[str, np.ndarray]:
    """Step 1 of §2.6: centres (2,) of every object, in the order of ``placements``."""
    for _ in range(MAX_ATTEMPTS):
        placed: list[tuple[float, float, float]] = []
        for placement in placements:
            for _ in range(CANDIDATES_PER_OBJECT):
                xy = placement.draw(rng)
                if _is_clear(xy, placement.keepout, placed):
                    placed.append((xy[0], xy[1], placement.keepout))
                    break
            else:
                break
        else:
            return {p.name: np.array(xy[:2]) for p, xy in zip(placements, placed, strict=True)}
    raise ResamplingError(f"no valid layout in {MAX_ATTEMPTS} attempts")


def sample_yaws(rng: np.random.RandomState, count: int) -> list[float]:
    """Steps 2-3 of §2.6: ``count`` yaws, one uniform in [0, 2 pi) each, drawn in order."""
    return [rng.uniform(0.0, FULL_TURN) for _ in range(count)]


def resample(
    rng: np.random.RandomState,
    placement: Placement,
    others: list[tuple[np.ndarray, float]],
) -> np.ndarray:
    """Draw ``placement`` again until it clears every ``(centre, keepout)`` in ``others``."""
    placed = [(float(xy[0]), float(xy[1]), keepout) for xy, keepout in others]
    for _ in range(MAX_ATTEMPTS):
        xy = placement.draw(rng)
        if _is_clear(xy, placement.keepout, placed):
            return np.array(xy)
    raise ResamplingError(f"no valid position for {placement.name} in {MAX_ATTEMPTS} attempts")
