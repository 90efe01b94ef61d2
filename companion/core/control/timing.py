"""The step interval every controller integrates over."""

from __future__ import annotations

from companion.errors import InputRejected


class StepTimer:
    """The interval since the previous step: 0 on the first step after ``reset()``; time going
    backwards is rejected."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.previous_s: float | None = None

    @property
    def started(self) -> bool:
        return self.previous_s is not None

    def elapsed(self, t_s: float) -> float:
        previous, self.previous_s = self.previous_s, t_s
        if previous is None:
            return 0.0
        if not t_s >= previous:
            self.previous_s = previous
            raise InputRejected(f"t_s = {t_s!r}: must not be before the previous step's {previous!r}")
        return t_s - previous
