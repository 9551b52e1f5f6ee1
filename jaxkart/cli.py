"""What the top-level scripts share: absl's and ml_collections' errors on a bad flag, a bad
config override or a broken config file, as one line."""

from __future__ import annotations

import ast
import sys

from absl import flags

BAD_FLAG = (flags.Error, AttributeError, KeyError, TypeError, ValueError)


def last_line(text: str) -> str:
    return [line for line in text.splitlines() if line.strip()][-1].strip()


def flag_error(error: Exception, prefix: str) -> str:
    """The error as one line, `<prefix>error: ...`."""
    message = str(error)
    if message[:1] in "'\"" and message[-1:] == message[:1]:  # a repr()'d message
        message = ast.literal_eval(message)
    if isinstance(error, AttributeError):
        message = f"unknown config field {message}"
    if "Traceback" in message:  # an error inside the config file: keep its last line
        message = message.split("Traceback")[0] + last_line(message)
    return f"{prefix}error: {' '.join(message.split())}"


def flags_parser(prefix: str):
    """An absl flags_parser that reports a bad flag or override as one line and exits."""
    def parse(argv):
        try:
            return flags.FLAGS(argv)
        except BAD_FLAG as e:
            sys.exit(flag_error(e, prefix))
    return parse
