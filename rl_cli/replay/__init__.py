"""Replay: the uniform buffer (each observation stored once) and LAP's prioritized one (replay group)."""
