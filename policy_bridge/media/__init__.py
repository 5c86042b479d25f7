"""Video and audio decoding on one timeline, and the 1-second windows cut from it."""
