"""Each epoch's metrics as TensorBoard scalars (``--tensorboard DIR``), beside metrics.jsonl.

tensorboardX writes the event files; it is an optional extra (``steve-audio[tensorboard]``),
imported only when a run asks for scalars. Every numeric field of an epoch's metrics line is
one scalar, tagged with the field's name, at the epoch as its step.
"""

from jaxclip.errors import UserInputError, option
from jaxclip.fileio import check_out_dir

INSTALL_HINT = "pip install 'steve-audio[tensorboard]' (or pip install tensorboardX)"


def check_scalar_dir(log_dir) -> None:
    """Refuses ``--tensorboard DIR`` before training starts: tensorboardX missing, or DIR a
    file."""
    if log_dir is None:
        return
    try:
        import tensorboardX  # noqa: F401
    except ImportError:
        raise UserInputError(
            f"{option('tensorboard')} needs tensorboardX: {INSTALL_HINT}"
        ) from None
    check_out_dir(log_dir, name=option("tensorboard"))


def purge_step(first_epoch: int) -> int | None:
    """The first step whose events a run starting at ``first_epoch`` purges: a resume (past
    epoch 1) rewrites every epoch from its first on; a fresh run purges nothing."""
    return first_epoch if first_epoch > 1 else None


class ScalarLog:
    """One run's event file. ``first_epoch`` > 1 is a resume: the events of that epoch and
    later, written before the run was stopped, are purged so TensorBoard shows each epoch
    once, as metrics.jsonl (truncated to its checkpoint) does. ``make_writer``: a class with
    SummaryWriter's constructor, ``add_scalar``, ``flush`` and ``close`` (tensorboardX's by
    default)."""

    def __init__(self, log_dir, first_epoch: int, make_writer=None):
        if make_writer is None:
            from tensorboardX import SummaryWriter as make_writer
        self.writer = make_writer(str(log_dir), purge_step=purge_step(first_epoch))

    def write(self, record: dict) -> None:
        for key, value in record.items():
            if key != "epoch" and isinstance(value, int | float) and not isinstance(value, bool):
                self.writer.add_scalar(key, value, record["epoch"])
        self.writer.flush()  # A watcher sees each epoch as it ends.

    def close(self) -> None:
        self.writer.close()
