"""The sweep command: specs, the kinds of run it sweeps, the run and its plot."""
