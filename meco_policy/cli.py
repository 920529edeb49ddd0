"""Command-line entry: typed errors become one `prog: error: ...` line and exit code 2, not a traceback."""
from __future__ import annotations

import sys
from typing import Callable, NoReturn, Sequence

EXIT_ERROR = 2


def _user_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that describe bad input or a missing resource (bugs keep their traceback)."""
    import gymnasium.error

    from meco_envs.errors import MecoEnvError
    from meco_policy.errors import MecoPolicyError

    return (MecoPolicyError, MecoEnvError, gymnasium.error.Error, FileNotFoundError)


def run_cli(prog: str, main: Callable[[Sequence[str] | None], object], argv: Sequence[str] | None = None) -> NoReturn:
    """Run `main(argv)` and exit 0, or print a one-line error and exit 2 on a user error."""
    try:
        main(argv)
    except _user_errors() as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_ERROR)
    sys.exit(0)
