"""Lowest layer: files, signals, zoo resolution and merge, size presets, the pretrained checkpoint format, checks."""
