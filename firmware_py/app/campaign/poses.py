"""Start poses of a campaign (the ``poses`` section): a list, a grid or a seeded random
draw in an annulus around the target (the origin). Units: m, deg."""

from __future__ import annotations

import itertools
import math
from typing import Annotated

import numpy as np
from pydantic import AfterValidator, BaseModel, Field, model_validator

from firmware_py.core.schema import STRICT
from hil_sim.config import START_CLEARANCE_M, StartPose

#: Most start poses (and runs) one campaign may hold.
MAX_RUNS = 1_000_000


def unique(values: list) -> list:
    """``values`` when its items are distinct; raises ValueError naming a repeat (linear
    time: hashable items, lists as tuples)."""
    first: dict = {}
    for i, v in enumerate(values):
        key = tuple(v) if isinstance(v, list) else v
        if key in first:
            raise ValueError(f"item {i} repeats item {first[key]} ({v!r})")
        first[key] = i
    return values


def _check_axis(axis: tuple[float, float, int]) -> tuple[float, float, int]:
    start, stop, count = axis
    if not (math.isfinite(start) and math.isfinite(stop) and math.isfinite(stop - start)):
        raise ValueError("start and stop must be finite (and so must stop - start)")
    if not 1 <= count <= MAX_RUNS:
        raise ValueError(f"count must be 1..{MAX_RUNS}, got {count}")
    if count > 1 and not start < stop:
        raise ValueError(f"start ({start:g}) must be below stop ({stop:g}) when count > 1")
    return axis


def _check_radii(radii: tuple[float, float]) -> tuple[float, float]:
    lo, hi = radii
    if not (math.isfinite(lo) and math.isfinite(hi * hi) and 0.01 <= lo < hi):
        raise ValueError("must be [inner, outer] m with 0.01 <= inner < outer "
                         "(outer squared finite)")
    return radii


#: A grid axis [start, stop, count] (numpy.linspace).
GridAxis = Annotated[tuple[float, float, int], AfterValidator(_check_axis)]
PoseList = Annotated[list[StartPose], Field(min_length=1), AfterValidator(unique)]


class Grid(BaseModel):
    """Start poses on a grid: x, z (m) and phi_deg (deg), each [start, stop, count].
    Grid points at the target (the origin) are left out."""

    model_config = STRICT

    x: GridAxis
    z: GridAxis
    phi_deg: GridAxis


class RandomPoses(BaseModel):
    """count start poses drawn uniformly by area in the annulus radius_m [inner, outer] m
    around the target, any heading, from ``seed`` (positions rounded to 1 mm, headings to
    0.01 deg)."""

    model_config = STRICT

    count: int = Field(ge=1, le=MAX_RUNS)
    radius_m: Annotated[tuple[float, float], AfterValidator(_check_radii)]
    seed: int = Field(default=0, ge=0, le=2**63 - 1)


class Poses(BaseModel):
    """Exactly one of ``list`` ([x m, z m, phi deg], ...), ``grid`` or ``random``."""

    model_config = STRICT

    list: PoseList | None = None
    grid: Grid | None = None
    random: RandomPoses | None = None

    @model_validator(mode="after")
    def _exactly_one(self) -> Poses:
        given = [k for k in ("list", "grid", "random") if getattr(self, k) is not None]
        if not given:
            raise ValueError("give one of list, grid, random")
        if len(given) > 1:
            raise ValueError(f"give only one of list, grid, random, not {' and '.join(given)}")
        if self.count() == 0:
            raise ValueError("every grid point is the target (the origin)")
        return self

    def count(self) -> int:
        """Number of start poses."""
        if self.random is not None:
            return self.random.count
        if self.list is not None:
            return len(self.list)
        xs, zs = np.linspace(*self.grid.x), np.linspace(*self.grid.z)
        near = sum(int(np.count_nonzero(np.hypot(x, zs) < START_CLEARANCE_M))
                   for x in xs[np.abs(xs) < START_CLEARANCE_M])
        return (xs.size * zs.size - near) * self.grid.phi_deg[2]

    def expand(self) -> list[tuple[float, float, float]]:
        """The start poses (x m, z m, phi deg), in file / grid / draw order."""
        if self.list is not None:
            return [tuple(float(v) for v in p) for p in self.list]
        if self.grid is not None:
            axes = [np.linspace(*a) for a in (self.grid.x, self.grid.z, self.grid.phi_deg)]
            return [(float(x), float(z), float(phi))
                    for x, z, phi in itertools.product(*axes)
                    if math.hypot(x, z) >= START_CLEARANCE_M]
        r = self.random
        rng = np.random.default_rng(r.seed)
        lo, hi = r.radius_m
        radius = np.sqrt(rng.uniform(lo * lo, hi * hi, r.count))
        angle = rng.uniform(-math.pi, math.pi, r.count)
        phi = rng.uniform(-180.0, 180.0, r.count)
        return [(round(float(d * math.sin(a)), 3), round(float(-d * math.cos(a)), 3),
                 round(float(h), 2)) for d, a, h in zip(radius, angle, phi, strict=True)]
