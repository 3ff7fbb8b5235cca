"""The one exception type the CLI turns into a one-line error and a non-zero exit."""

from __future__ import annotations


class CsqlError(Exception):
    """A user-facing error: bad input, a mismatched or corrupt file, an unknown name.

    The message is a complete sentence that says what is wrong and, where it helps,
    what to do instead. The CLI prints it as ``error: <message>`` and exits with 1.

    ``field``: the argument or config field the message is about, in the library's terms (``steps``,
    ``threads_per_trial``, ``set`` for the ``key=value`` overrides); the message then follows it:
    ``CsqlError("must be >= 1 (got 0)", field="steps")`` reads ``steps must be >= 1 (got 0)``. The CLI names the
    command's flag for that field instead (``--steps must be >= 1 (got 0)``).
    """

    def __init__(self, message: str = "", *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field

    def __str__(self) -> str:
        return self.worded()

    def worded(self, name: str | None = None) -> str:
        """The message with its field called ``name`` (the field's own name when None)."""
        subject = name if name is not None else self.field
        if not subject:
            return self.message
        return f"{subject}{'' if self.message.startswith(':') else ' '}{self.message}"

    def referenced(self) -> str:
        """The message with its field as a reference (`` `steps` must be ...``), for a message that quotes it: the
        CLI still names the field's flag there."""
        return self.worded(f"`{self.field}`") if self.field else self.message

    def __reduce__(self):  # picklable with its field (errors cross processes in sweeps)
        return _rebuild, (type(self), self.message, self.field)


def _rebuild(cls: type[CsqlError], message: str, field: str | None) -> CsqlError:
    return cls(message, field=field)


def one_line(err: BaseException, limit: int = 200) -> str:
    """An exception's message on one line (whitespace and newlines collapsed), at most ``limit`` characters."""
    return " ".join(str(err).split())[:limit]
