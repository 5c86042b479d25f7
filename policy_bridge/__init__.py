"""The torch side: modules and files in the original layouts, media decoding, the dataset
builder, export, audio and video goals, rollouts, and the torch peers of the benchmarks."""
