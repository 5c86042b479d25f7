"""The training engine any model uses: epochs, recipes, host streaming, checkpoints, run
directories, and the trials of a sweep."""
