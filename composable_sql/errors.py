"""The one exception type the CLI turns into a one-line error and a non-zero exit."""


class CsqlError(Exception):
    """A user-facing error: bad input, a mismatched or corrupt file, an unknown name.

    The message is a complete sentence that says what is wrong and, where it helps,
    what to do instead. The CLI prints it as ``error: <message>`` and exits with 1.
    """


def one_line(err: BaseException, limit: int = 200) -> str:
    """An exception's message on one line (whitespace and newlines collapsed), at most ``limit`` characters."""
    return " ".join(str(err).split())[:limit]
