"""Errors the command line reports as one line with exit code 2."""

import re

_FIELD = re.compile("\x1f(\\w+)\x1f")
_COMMAND = re.compile("\x1e(\\w+)\x1e")


def field(name: str) -> str:
    """A setting's place in a ``UserInputError`` message: the library names the field
    (``batch_size``, a row of a kind's ``jaxclip.train.settings`` table), the command line
    renders it as its flag (``--batch-size``)."""
    return f"\x1f{name}\x1f"


def option(name: str) -> str:
    """A command's other inputs in a ``UserInputError`` message: a path (``out``), a switch
    (``resume``), where and how a run trains (``devices``). Named by the library as its
    parameter, rendered by the command line as its flag, as ``field`` is."""
    return field(name)


def command(name: str) -> str:
    """A command of this tool in a ``UserInputError`` message (``merge_dataset``, which makes
    what is missing): the library names it, the command line renders it as it is typed
    (``steve-audio merge-dataset``)."""
    return f"\x1e{name}\x1e"


def first_line(error: BaseException) -> str:
    """The first line of ``error``'s message ("" for none): a driver's or runtime's message
    may run to many lines, and a one-line error quotes only its start."""
    lines = str(error).strip().splitlines()
    return lines[0] if lines else ""


class UserInputError(Exception):
    """Bad input from the user: a file, a setting or a run directory we cannot use.

    The CLI prints the message on one line and exits with code 2, without a traceback. The
    settings it is about are marked in it with ``field``: ``fields`` names them, ``str``
    shows them as the library's field names and ``render`` as the caller names them.
    """

    def __init__(self, message: str):
        super().__init__(message)
        self.fields = tuple(dict.fromkeys(_FIELD.findall(message)))

    def render(self, name_of=lambda name: name, command_of=lambda name: name) -> str:
        named = _FIELD.sub(lambda match: name_of(match.group(1)), self.args[0])
        return _COMMAND.sub(lambda match: command_of(match.group(1)), named)

    def __str__(self) -> str:
        return self.render()


class TrainingDivergedError(Exception):
    """The loss became NaN or Inf; the last good checkpoint is left in place."""
