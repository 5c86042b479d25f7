"""The demo: synthesise, train, evaluate, export and plot, end to end."""
