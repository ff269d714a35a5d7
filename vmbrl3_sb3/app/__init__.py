"""The `vmbrl3` commands: CLI, train / resume / evaluate / imagine / plot, run folders, `-p` parsing."""
