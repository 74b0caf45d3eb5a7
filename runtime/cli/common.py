"""Helpers shared by the thin CLIs: one-line errors and a non-zero exit."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any

import click

from ..core.errors import NightlocError
from ..describe.manifest import scales_problem


def friendly_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn NightlocError / OSError / ValueError into ``Error: ...`` and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (NightlocError, OSError, ValueError) as e:
            click.echo(f"Error: {e}", err=True)
            sys.exit(2)

    return wrapper


def not_landed(command: str, issue: int) -> Callable[[], None]:
    """A console script whose issue has not landed yet: says so and exits non-zero."""

    def main() -> None:
        click.echo(f"{command}: not implemented yet (issue #{issue} has not landed)", err=True)
        sys.exit(3)

    return main


def parse_scales(text: str) -> list[float]:
    """``"1,0.7071,0.5"`` -> ``[1.0, 0.7071, 0.5]`` (finite positive numbers, as a manifest holds)."""
    try:
        scales = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise click.BadParameter(f"{text!r}: expected comma-separated numbers such as 1,0.7071,0.5") from None
    why = scales_problem(scales)
    if why is not None:
        raise click.BadParameter(f"{text!r}: scales {why}")
    return scales


def scales_option(ctx: click.Context, param: click.Parameter, value: str | None) -> list[float] | None:
    """click callback: ``--scales 1,0.7071,0.5`` -> ``[1.0, 0.7071, 0.5]`` (errors name the option)."""
    return None if value is None else parse_scales(value)
