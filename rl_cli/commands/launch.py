"""The console commands' entry points: from their first line a SIGTERM or Ctrl-C is only noted, so one that comes
while Python still imports the command's modules stops it with one line instead of a traceback from an import.

rl-train hands the noted signal to its own graceful stop ("stopped by SIGINT during start-up, before anything was
written"); the other commands, which have nothing to save, stop right after their imports with that line.
"""

from __future__ import annotations

import signal
import sys

from rl_cli.training import graceful_stop as signals


def _stop_if_noted(command: str) -> None:
    signum = signals.early_signal()
    if signum is not None:
        print(f"{command}: stopped by {signal.Signals(signum).name} during start-up", file=sys.stderr, flush=True)
        sys.exit(128 + signum)


def _restore_defaults() -> None:
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def train() -> None:
    signals.catch_early()
    from rl_cli.commands.train import cli

    cli()


def evaluate() -> None:
    signals.catch_early()
    from rl_cli.commands.evaluate import cli

    _stop_if_noted("rl-eval")
    _restore_defaults()
    cli()


def export() -> None:
    signals.catch_early()
    from rl_cli.commands.export import cli

    _stop_if_noted("rl-export")
    _restore_defaults()
    cli()


def report() -> None:
    signals.catch_early()
    from rl_cli.commands.report import cli

    _stop_if_noted("rl-report")
    _restore_defaults()
    cli()
