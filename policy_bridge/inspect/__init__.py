"""See what a goal asks for: its nearest dataset windows, their frames, and the prompts compared."""
