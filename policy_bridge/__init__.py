"""Everything torch: modules in the original layouts, export, audio goals and rollouts."""
