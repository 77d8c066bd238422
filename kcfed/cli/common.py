"""What the command-line tools share: logging set-up, ``key=value`` options, clean errors, signals.

Stopping: :func:`terminate_as_interrupt` makes SIGTERM and SIGINT raise :class:`Interrupted` (a
``KeyboardInterrupt`` that knows its signal) in the main thread, so ``finally`` blocks close the
zenoh session; :func:`user_errors` and :func:`run_app` turn it into one line on stderr
(``interrupted by SIGTERM``) and the shell's exit code for that signal: 128 + its number, 143
for SIGTERM and 130 for SIGINT (Ctrl-C). A command stopped so ends with ``os._exit`` once its
``finally`` blocks, atexit handlers and logs are done (:func:`_exit_stopped`).
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import json
import logging
import os
import signal
import sys
from collections.abc import Iterator, Sequence
from typing import Any, NoReturn, cast

import typer

from kcfed.errors import KcfedError

__all__ = [
    "Interrupted",
    "check_endpoints",
    "fail",
    "interrupt_exit_code",
    "parse_pairs",
    "parse_value",
    "run_app",
    "setup_logging",
    "signal_in_chain",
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


def check_endpoints(endpoints: Sequence[str], flag: str, *, listen: bool = False) -> list[str]:
    """The endpoints, each checked by :func:`kcfed.protocol.link.check_endpoint`; a bad one is a
    one-line usage error naming ``flag``, before anything connects."""
    from kcfed.protocol.link import check_endpoint  # imports zenoh: not at --help

    try:
        return [check_endpoint(e, listen=listen) for e in endpoints]
    except ValueError as exc:
        fail(f"{flag}: {exc}")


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


def _usage_errors() -> type[Exception]:
    """What a usage error raises: typer's own exception from typer 0.21 on (it vendors click),
    click's before (``kcfed[flower]`` installs such a typer, as flwr 1.42 asks)."""
    own: Any = getattr(typer, "TyperException", None)
    if own is None:
        own = importlib.import_module("click").ClickException
    return cast(type[Exception], own)


_USAGE_ERRORS = _usage_errors()


def plain_help() -> None:
    """Help without rich: kcfed's apps ask for it (``rich_markup_mode=None``), but typer before
    0.21 (the one ``kcfed[flower]`` installs) escapes ``[default: ...]`` for rich whenever rich
    is installed, and the help then shows ``\\[default: ...]``."""
    if getattr(typer, "TyperException", None) is None:
        typer_core = importlib.import_module("typer.core")
        typer_core.HAS_RICH = False  # type: ignore[attr-defined]


class _Stopped(typer.Exit):
    """The exit of a command stopped by a signal (:func:`user_errors` has said so)."""


def _exit_stopped(code: int, hard: bool) -> NoReturn:
    """End a process stopped by a signal. ``hard``: run the atexit handlers, flush the logs and
    the standard streams, then ``os._exit(code)``. Interpreter finalization would kill the
    threads zenoh's runtime may still call Python from, and on Python 3.11 a thread killed in
    Rust code aborts the process ("FATAL: exception not rethrown", SIGABRT) instead of letting it
    exit with 128 + the signal."""
    if not hard:
        sys.exit(code)
    with contextlib.suppress(Exception):
        atexit._run_exitfuncs()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def run_app(app: typer.Typer, prog: str, *, hard_stop: bool = True) -> None:
    """Run a typer app; usage errors (bad flags, bad values) become one line on stderr.

    ``hard_stop=False`` keeps a stop by signal a plain ``SystemExit`` (for calling this in a
    process that goes on, as tests do)."""
    plain_help()
    try:
        rv = app(standalone_mode=False, prog_name=prog)
    except _Stopped as exc:
        _exit_stopped(int(exc.exit_code), hard_stop)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt) as exc:
        _exit_stopped(_interrupted(exc), hard_stop)
    except _USAGE_ERRORS as exc:  # bad flags and values (typer's or click's own exceptions)
        fmt = getattr(exc, "format_message", None)
        message = fmt() if callable(fmt) else str(exc)
        message = " ".join(message.split())
        typer.echo(f"error: {message} (see '{prog} --help')", err=True)
        sys.exit(int(getattr(exc, "exit_code", 2)))
    except Exception as exc:
        stop = signal_in_chain(exc)
        if stop is None:
            raise
        _exit_stopped(_interrupted(stop), hard_stop)
    sys.exit(rv if isinstance(rv, int) else 0)


def signal_in_chain(exc: BaseException) -> KeyboardInterrupt | None:
    """The stop by signal that ``exc`` wraps, if any: a signal handler's :class:`Interrupted`
    raised while Python runs a hook that wraps errors (a class's ``__set_name__`` during an
    import turns it into a ``RuntimeError``) is that error's ``__cause__``, and still a stop."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


class Interrupted(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM or SIGINT once :func:`terminate_as_interrupt` ran."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signum)
        self.signum = int(signum)

    @property
    def signame(self) -> str:
        try:
            return signal.Signals(self.signum).name
        except ValueError:
            return f"signal {self.signum}"


def interrupt_exit_code(exc: BaseException | None = None) -> int:
    """128 + the signal's number (143 for SIGTERM); 130 for a plain Ctrl-C or ``typer.Abort``."""
    return 128 + (exc.signum if isinstance(exc, Interrupted) else int(signal.SIGINT))


def _interrupted(exc: BaseException) -> int:
    """Print the one line of a stop by signal; return its exit code."""
    name = exc.signame if isinstance(exc, Interrupted) else "SIGINT"
    typer.echo(f"interrupted by {name}", err=True)
    return interrupt_exit_code(exc)


def terminate_as_interrupt() -> None:
    """Make SIGTERM and SIGINT raise :class:`Interrupted`, so ``finally`` blocks close sessions.

    A SIGINT that is ignored (``nohup``, a background job of a script) stays ignored. Only the
    main thread can set handlers; elsewhere this does nothing.
    """

    def handler(signum: int, frame: Any) -> None:
        raise Interrupted(signum)

    with contextlib.suppress(ValueError):  # not the main thread
        signal.signal(signal.SIGTERM, handler)
        if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
            signal.signal(signal.SIGINT, handler)


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn kcfed's errors into one-line messages, and a stop by signal into its exit code."""
    try:
        yield
    except KcfedError as exc:
        fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__, 1)
    except KeyboardInterrupt as exc:
        raise _Stopped(_interrupted(exc)) from None
    except Exception as exc:
        stop = signal_in_chain(exc)
        if stop is None:
            raise
        raise _Stopped(_interrupted(stop)) from None
