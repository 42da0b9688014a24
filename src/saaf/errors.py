"""One error type for everything a user can get wrong: it names the file or value and the problem."""

from __future__ import annotations

from pathlib import Path


class SaafError(Exception):
    """A user-facing error. The CLI prints ``error: <where>: <problem>`` on one line and exits 2.

    ``where`` is the file, folder, option or value at fault; ``problem`` says what is wrong with it
    (and, where it helps, what to do).
    """

    def __init__(self, where: str | Path, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


class MissingDependency(SaafError):
    """An optional dependency is missing; names the pip extra that installs it."""

    def __init__(self, package: str, extra: str, purpose: str) -> None:
        super().__init__(package, f"not installed; {purpose} needs it: pip install 'saaf[{extra}]'")
