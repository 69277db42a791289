"""The console commands: rl-train, rl-eval, rl-export, rl-report, and their entry points (launch.py)."""
