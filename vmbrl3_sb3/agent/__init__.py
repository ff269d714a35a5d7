"""Stage 3: the VMBRL3 agent (policy, world model, behavior, replay, safe loading, numerical health)."""
