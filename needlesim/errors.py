"""Errors a user can cause. The command line prints their one-line message and exits 2."""

from __future__ import annotations

from collections.abc import Mapping


class NeedlesimError(ValueError):
    """A user's mistake (bad scenario, bad model, unreachable viewer...).

    The message is one line naming the file, the field and what is allowed.
    """

    def __init__(self, message: str, *, file: str | None = None, field: str | None = None):
        parts = [p for p in (file, field) if p]
        full = ": ".join([*parts, message])
        super().__init__(full)
        self.message, self.file, self.field = message, file, field

    def named(self, names: Mapping[str, str]) -> str:
        """The one line with an argument of an API call named as ``names`` names it:
        the command line maps {"runs": "--runs", ...} so that its errors name its flags.

        An argument's error has ``file`` the call ("needlesim.sweep()") or None, and
        ``field`` the argument; any other error (a scenario file's field) is unchanged.
        """
        call = self.file is None or self.file.endswith("()")
        if call and self.field is not None and self.field in names:
            return f"{names[self.field]}: {self.message}"
        return str(self)


class ScenarioError(NeedlesimError):
    """A scenario file, an override or an argument is malformed or out of range."""


class ModelError(NeedlesimError):
    """An MJCF model is missing, malformed, or does not compile."""


class NeedlesimWarning(UserWarning):
    """needlesim's own warnings; the command line prints each as one line."""


class AccuracyWarning(NeedlesimWarning):
    """A run's numbers are computed, but a setting makes them inaccurate (e.g. a fixed
    RK4 step too coarse for the loop's fastest pole)."""


class CompileNotice(NeedlesimWarning):
    """numba is about to compile a kernel that neither the ahead-of-time build nor
    numba's cache has (a wheel's first run, a new part): once, tens of seconds."""


class StiffnessWarning(NeedlesimWarning):
    """A run's numbers are accurate, but its loop is stiff for the explicit
    error-controlled integrator (dopri5): stability, not accuracy, bounds its step, so it
    takes many more steps than its tolerance asks for (measurement.integrator 'rodas4'
    does not)."""
