"""How much of the CPU the hypervisor took during a bench: a virtual machine's vCPUs wait
while the host runs someone else's work ("steal" in /proc/stat), and every figure of that
bench is then of a share of the host, not of the host."""

from pathlib import Path

PROC_STAT = Path("/proc/stat")
# Below this share of stolen time a bench's figures are the host's own, up to its noise.
STEAL_WARNING_SHARE = 0.05


def cpu_times(stat: Path = PROC_STAT) -> tuple[int, int] | None:
    """(stolen, total) CPU ticks since boot, over every CPU; None where there is no
    /proc/stat (not Linux)."""
    try:
        fields = stat.read_text().splitlines()[0].split()
    except OSError:
        return None
    if fields[0] != "cpu":
        return None
    # user nice system idle iowait irq softirq steal: guest time is inside user already.
    ticks = [int(value) for value in fields[1:9]]
    ticks += [0] * (8 - len(ticks))
    return ticks[7], sum(ticks)


def steal_line(before, after) -> str | None:
    """One line giving the share of CPU time stolen between two ``cpu_times``, with a warning
    where it reaches ``STEAL_WARNING_SHARE``; None where it cannot be told."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    share = (after[0] - before[0]) / (after[1] - before[1])
    line = f"cpu time stolen by the hypervisor during this bench: {share:.1%}"
    if share >= STEAL_WARNING_SHARE:
        line += (
            "; warning: the host ran other work on these vCPUs, so every figure above is of "
            "a share of it (rerun on a quiet host to compare)"
        )
    return line
