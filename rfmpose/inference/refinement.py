"""Refinement passes: the flow started again from its own estimate (not in the paper).

After the first estimate (K candidates integrated from the prior, ranked and aggregated), each
pass starts the flow at time ``start`` from the current estimate ``x̂``,
``x_start = start·x̂ + (1 − start)·ε`` with fresh prior draws ``ε`` (the warm start tracking uses
with the previous frame's pose), integrates the remaining ``steps`` steps, and ranks and
aggregates the K new candidates as the first pass did. The new candidates lie near the estimate,
so the ranker chooses among close alternatives instead of among the modes of the whole prior.
docs/concepts.md ("Refinement passes") says what it does; docs/results.md has the measurements.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rfmpose.errors import UserError


@dataclass(frozen=True)
class Refinement:
    """How an estimate is refined (config ``sampling.refine``).

    Attributes:
        passes: Refinement passes after the first estimate (0: off).
        start: Flow time each pass starts at, in (0, 1): the weight of the estimate in the start
            state (higher: closer to it).
        steps: Integration steps of a pass, from ``start`` to 1.
    """

    passes: int = 1
    start: float = 0.9
    steps: int = 2

    def __post_init__(self) -> None:
        if isinstance(self.passes, bool) or not isinstance(self.passes, int) or self.passes < 0:
            raise UserError(f"sampling.refine.passes={self.passes!r}; expected an integer >= 0")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise UserError(f"sampling.refine.steps={self.steps!r}; expected an integer >= 1")
        if isinstance(self.start, bool) or not isinstance(self.start, (int, float)) or not 0.0 < self.start < 1.0:
            raise UserError(f"sampling.refine.start={self.start!r}; expected a number in (0, 1)")

    @classmethod
    def of(cls, value: Any) -> "Refinement":
        """A refinement from a config value: an instance, a mapping of its fields (missing ones
        take the defaults), an int (the passes), or None / False (off).

        Raises:
            UserError: An unknown key or an invalid value, named.
        """
        if isinstance(value, cls):
            return value
        if value is None or value is False:
            return cls(passes=0)
        if isinstance(value, int) and not isinstance(value, bool):
            return cls(passes=value)
        if isinstance(value, Mapping):
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(value) - names)
            if unknown:
                raise UserError(f"sampling.refine: unknown key {unknown[0]!r}; expected {sorted(names)}")
            return cls(**{key: value[key] for key in value})
        raise UserError(f"sampling.refine={value!r}; expected a mapping of passes, start, steps (or an int)")

    def as_dict(self) -> dict[str, Any]:
        """The fields as a plain mapping (for configs and saved settings)."""
        return dataclasses.asdict(self)
