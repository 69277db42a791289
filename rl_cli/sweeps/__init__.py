"""Multirun sweeps: the sweep's index.csv, per-job threads from the launcher, a signal that stops a sweep."""
