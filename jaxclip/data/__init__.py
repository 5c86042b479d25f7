"""Data readers: paired embedding arrays, built DS/ folders, splits and synthetic data."""
