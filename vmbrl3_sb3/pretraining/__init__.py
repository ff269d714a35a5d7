"""Stages 1 and 2: video collection and data, the encoder and task-agnostic world-model trainer."""
