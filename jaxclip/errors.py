"""Errors the command line reports as one line with exit code 2."""


class UserInputError(Exception):
    """Bad input from the user: a file, a flag or a run directory we cannot use.

    The CLI prints the message on one line and exits with code 2, without a traceback.
    """


class TrainingDivergedError(Exception):
    """The loss became NaN or Inf; the last good checkpoint is left in place."""
