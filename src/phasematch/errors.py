"""What the commands share for a user's mistake: UsageError for an option or argument they
cannot use, error_message (any error as one line) and positive (an argparse type). The CLI
prints such errors as one line and exits 2 (cli.user_errors)."""

import argparse


class UsageError(ValueError):
    """A command-line option or argument that is wrong: the message names it."""


def error_message(exc: BaseException) -> str:
    """``exc`` as one line: "file: reason" for an OS error, whitespace folded otherwise (a
    library's message may span lines)."""
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return " ".join(str(exc).split())


def positive(kind: type[int] | type[float]):
    """An argparse ``type`` that takes a number of ``kind`` above 0 (a count, a budget)."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be above 0, got {text}")
        return value

    parse.__name__ = f"positive {kind.__name__}"
    return parse
