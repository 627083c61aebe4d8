"""The one error path of every console script (pyproject [project.scripts]).

- `ArgumentParser`: argparse whose usage errors are one line on stderr, exit code 2.
- `positive_float`, `non_negative_float`, `positive_int`, `non_negative_int`, `int_range`:
  argparse `type=` functions, so a bad number is rejected at parse time.
- `console_main(prog)`: decorates a script's `main(argv)`. A user error (a bad file, a
  bad config, a port in use, a router that cannot be reached, ...: `USER_ERRORS`) becomes
  `prog: error: <text>` on stderr and exit code 2 (or the error's own `exit_code`), with no
  traceback; Ctrl-C exits 130; a closed stdout (`tool | head`) exits 141, as a
  SIGPIPE would, silently. Anything else is a bug and keeps its traceback.
- `quiet_opencv()`: OpenCV's own log (`[ WARN:0@0.256] global cap_v4l.cpp ...`) off, so
  the tools' clean errors are the only lines; `console_main` calls it.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from collections.abc import Callable

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE

# Error types that are the user's input, not a bug: module -> class names. Looked up only
# in modules already imported (a type from a module never imported cannot have been raised).
USER_ERRORS: dict[str, tuple[str, ...]] = {
    "common.config": ("ConfigError",),
    "common.transport": ("TransportError",),
    "common.messages": ("MessageError",),
    "services.camera_agent.sources": ("SourceError", "SourceLost"),
    "services.camera_agent.ring_classifier": ("ModelFileError",),
    "services.calibrate.board": ("CalibrationError",),
    "services.recorder.mcapio": ("RecordingFileError",),
    "builtins": ("OSError",),  # a missing, unreadable or unwritable file named by the user
}


class CliError(Exception):
    """An error a tool reports as one line, with its own `exit_code`."""

    exit_code = 1


class UsageError(CliError):
    """A bad combination of options or a bad input found after parsing; exit code 2."""

    exit_code = EXIT_USAGE


def _user_error_types() -> tuple[type[BaseException], ...]:
    found: list[type[BaseException]] = [CliError]
    for module_name, names in USER_ERRORS.items():
        module = sys.modules.get(module_name)
        for name in names if module is not None else ():
            t = getattr(module, name, None)
            if isinstance(t, type) and issubclass(t, BaseException):
                found.append(t)
    return tuple(found)


def error_text(exc: BaseException) -> str:
    """One line: the error's text (OSError: its strerror and file name)."""
    if isinstance(exc, OSError) and exc.strerror and not isinstance(exc, BrokenPipeError):
        text = f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


def quiet_opencv() -> None:
    """Silence OpenCV's own logging (before and after cv2 is imported)."""
    if os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF") != "OFF":  # read when cv2 loads
        return  # the user chose a level
    cv2 = sys.modules.get("cv2")
    if cv2 is None:
        return
    try:  # already loaded: it reads the environment no more
        import cv2.utils.logging as cv_logging  # OpenCV 4.14 (cv2.setLogLevel is gone)

        cv_logging.setLogLevel(cv_logging.LOG_LEVEL_SILENT)
    except ImportError:
        try:
            cv2.setLogLevel(0)  # older OpenCV: 0 = LOG_LEVEL_SILENT
        except Exception:  # an OpenCV with neither: its warnings stay, nothing else changes
            pass


def _close_broken_stdout() -> None:
    # Python flushes stdout at exit and would report the broken pipe again: point it at devnull.
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def run_console(prog: str, main: Callable[[list[str] | None], int | None],
                argv: list[str] | None = None) -> int:
    """Run `main(argv)` with the error path described in the module docstring."""
    quiet_opencv()
    try:
        code = main(argv)
        sys.stdout.flush()
        return int(code or 0)
    except BrokenPipeError:
        _close_broken_stdout()
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except _user_error_types() as exc:
        print(f"{prog}: error: {error_text(exc)}", file=sys.stderr)
        code = getattr(exc, "exit_code", EXIT_USAGE)
        return code if isinstance(code, int) and code > 0 else EXIT_USAGE


def console_main(prog: str):
    """Decorator for a console script's `main(argv=None) -> int`: see `run_console`."""

    def wrap(main):
        @functools.wraps(main)
        def wrapped(argv: list[str] | None = None) -> int:
            return run_console(prog, main, argv)

        wrapped.unwrapped = main  # type: ignore[attr-defined]
        return wrapped

    return wrap


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line usage errors: `prog: error: ... (see prog --help)`, exit code 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# --- argparse type functions ---------------------------------------------------------------------


def _number(value: str, kind: type, what: str):
    try:
        x = kind(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {value!r}") from None
    if kind is float and x != x or x in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {value!r}")
    return x


def positive_float(value: str) -> float:
    x = _number(value, float, "a number")
    if not x > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {value!r}")
    return x


def non_negative_float(value: str) -> float:
    x = _number(value, float, "a number")
    if not x >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value!r}")
    return x


def positive_int(value: str) -> int:
    x = _number(value, int, "an integer")
    if x < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value!r}")
    return x


def non_negative_int(value: str) -> int:
    x = _number(value, int, "an integer")
    if x < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value!r}")
    return x


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def log_level(value: str) -> str:
    """A logging level name, any case (DEBUG, INFO, WARNING, ERROR)."""
    if value.upper() not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(LOG_LEVELS)}, got {value!r}")
    return value.upper()


def int_range(lo: int, hi: int) -> Callable[[str], int]:
    """An int in lo..hi (inclusive)."""

    def parse(value: str) -> int:
        x = _number(value, int, "an integer")
        if not lo <= x <= hi:
            raise argparse.ArgumentTypeError(f"expected an integer in {lo}..{hi}, got {value!r}")
        return x

    parse.__name__ = f"int_{lo}_{hi}"
    return parse


def float_at_least(lo: float) -> Callable[[str], float]:
    """A finite number >= lo."""

    def parse(value: str) -> float:
        x = _number(value, float, "a number")
        if not x >= lo:
            raise argparse.ArgumentTypeError(f"expected a number >= {lo:g}, got {value!r}")
        return x

    parse.__name__ = f"float_at_least_{lo:g}"
    return parse


__all__ = [
    "EXIT_BROKEN_PIPE", "EXIT_INTERRUPTED", "EXIT_USAGE", "USER_ERRORS", "ArgumentParser", "CliError",
    "UsageError",
    "console_main", "error_text", "float_at_least", "int_range", "log_level", "non_negative_float",
    "non_negative_int",
    "positive_float", "positive_int", "quiet_opencv", "run_console",
]
