"""Lowest layer: files, signals, zoo resolution and merge, size presets, the pretrained checkpoint format, checks."""

#: The package's version (``vmbrl3_sb3.__version__``), here so that every layer may record it.
__version__ = "0.1.0"
