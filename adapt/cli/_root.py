"""The `rgbx` command: one typer app; each part of the product registers its own commands."""
from __future__ import annotations

import signal
import sys
import threading

import click
import typer

from adapt.errors import ConfigError
from detector.errors import ModelError
from memory.errors import StoreError
from scenarios.errors import DataError

app = typer.Typer(
    name="rgbx",
    help="Scene-adaptive RGB-X object detection that keeps learning after deployment.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

def _click_classes(name: str) -> tuple[type, ...]:
    """click's exception class ``name`` and, for typer releases that vendor click (0.2x), the
    vendored twin: both can reach main() depending on the typer version installed."""
    found = [getattr(click.exceptions, name)]
    try:
        import typer._click.exceptions as vendored  # noqa: PLC0415 - only present in some typer releases

        found.append(getattr(vendored, name))
    except (ImportError, AttributeError):
        pass
    return tuple(found)


CLICK_EXIT, CLICK_ABORT, CLICK_ERROR = _click_classes("Exit"), _click_classes("Abort"), _click_classes("ClickException")

# Errors that mean "bad input", not "bug": printed as one line, exit code 2.
USER_ERRORS = (DataError, StoreError, ModelError, ConfigError, FileNotFoundError, NotADirectoryError)


@app.callback()
def _root() -> None:
    """Scene-adaptive RGB-X object detection that keeps learning after deployment."""


def _register() -> None:
    from adapt.cli import agent, data, env, loso, memory, model, render, viz, zoo

    for mod in (render, data, model, memory, agent, loso, viz, env, zoo):
        mod.register(app)


_register()


class Terminated(BaseException):
    """SIGTERM, raised like Ctrl-C so the same cleanup runs (temp folders, store transactions)."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated()


def main(argv: list[str] | None = None) -> None:
    """Entry point: run the app, turning known input errors into one clear line."""
    main_thread = threading.current_thread() is threading.main_thread()  # signal() works only there
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if main_thread else None
    try:
        rv = app(args=argv, standalone_mode=False)
        if isinstance(rv, int) and rv != 0:  # typer.Exit(code) comes back as a return value here
            if rv == 130:  # typer turns Ctrl-C into Exit(130) without a word
                print("rgbx: interrupted", file=sys.stderr)
            sys.exit(rv)
    except CLICK_EXIT as e:
        sys.exit(e.exit_code)
    except CLICK_ABORT:
        print("rgbx: aborted", file=sys.stderr)
        sys.exit(130)
    except CLICK_ERROR as e:  # a bad option or value: one line, like every other input error
        ctx = getattr(e, "ctx", None)
        hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
        print(f"rgbx: error: {e.format_message()}{hint}", file=sys.stderr)
        sys.exit(e.exit_code)
    except USER_ERRORS as e:
        print(f"rgbx: error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("rgbx: interrupted", file=sys.stderr)
        sys.exit(130)
    except Terminated:
        print("rgbx: terminated", file=sys.stderr)
        sys.exit(143)
    finally:
        if main_thread:  # a handler set from C reads back as None
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
