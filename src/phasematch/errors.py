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


def positive(kind: type[int] | type[float], *, zero: bool = False):
    """An argparse ``type`` that takes a number of ``kind`` above 0 (a count, a budget), or
    0 too where ``zero`` (a count that may turn something off)."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if not (value >= 0 if zero else value > 0):
            raise argparse.ArgumentTypeError(f"must be {'0 or more' if zero else 'above 0'}, "
                                             f"got {text}")
        return value

    parse.__name__ = f"{'non-negative' if zero else 'positive'} {kind.__name__}"
    return parse
