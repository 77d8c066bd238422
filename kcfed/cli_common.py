"""What the command-line tools share: logging set-up, ``key=value`` options, clean errors."""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import sys
from collections.abc import Iterator, Sequence
from typing import Any, NoReturn

import typer

from kcfed.errors import KcfedError

__all__ = [
    "fail",
    "parse_pairs",
    "parse_value",
    "run_app",
    "setup_logging",
    "terminate_as_interrupt",
    "user_errors",
]


def setup_logging(level: str = "INFO") -> None:
    """Log to stderr through rich when it is a terminal, plain lines otherwise."""
    lvl = getattr(logging, level.upper(), None)
    if not isinstance(lvl, int):
        fail(f"unknown log level {level!r}: use DEBUG, INFO, WARNING or ERROR")
    if sys.stderr.isatty():
        from rich.logging import RichHandler

        handler: logging.Handler = RichHandler(show_path=False, rich_tracebacks=False)
        fmt = "%(message)s"
    else:
        handler = logging.StreamHandler(sys.stderr)
        fmt = "%(asctime)s %(levelname)s %(name)s: %(message)s"
    logging.basicConfig(level=lvl, format=fmt, handlers=[handler], force=True)


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``error: message`` on one line and exit."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def parse_value(text: str) -> Any:
    """``"3"`` → 3, ``"0.5"`` → 0.5, ``"true"`` → True, ``"null"`` → None, else the string."""
    try:
        return json.loads(text)
    except (json.JSONDecodeError, TypeError):
        return text


def parse_pairs(pairs: Sequence[str] | None, what: str) -> dict[str, Any]:
    """``["a=1", "b=x"]`` → ``{"a": 1, "b": "x"}`` (values via :func:`parse_value`).

    A malformed item is a clean one-line error.
    """
    out: dict[str, Any] = {}
    for item in pairs or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            fail(f"{what} takes key=value, got {item!r}")
        out[key.strip()] = parse_value(value)
    return out


def run_app(app: typer.Typer, prog: str) -> None:
    """Run a typer app; usage errors (bad flags, bad values) become one line on stderr."""
    try:
        rv = app(standalone_mode=False, prog_name=prog)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except typer.TyperException as exc:  # typer's (vendored click) usage errors
        fmt = getattr(exc, "format_message", None)
        message = fmt() if callable(fmt) else str(exc)
        message = " ".join(message.split())
        typer.echo(f"error: {message} (see '{prog} --help')", err=True)
        sys.exit(int(getattr(exc, "exit_code", 2)))
    sys.exit(rv if isinstance(rv, int) else 0)


def terminate_as_interrupt() -> None:
    """Make SIGTERM behave like Ctrl-C, so ``finally`` blocks close the zenoh session."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    with contextlib.suppress(ValueError):  # not the main thread
        signal.signal(signal.SIGTERM, handler)


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn kcfed's errors into one-line messages and Ctrl-C into exit code 130."""
    try:
        yield
    except KcfedError as exc:
        fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__, 1)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        raise typer.Exit(130) from None
