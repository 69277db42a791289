"""A trained policy outside rl_cli: one module from a checkpoint (load_policy)."""
