"""The algorithms rl_cli trains, one subpackage each, found through this registry.

Each ``rl_cli/algorithms/<agent>/__init__.py`` declares an ``AlgorithmSpec`` named ``SPEC`` (its config on
``OffPolicyConfig``, its checks, its builder) without importing torch; its ``agent.py`` holds the ``Agent``. Adding
an algorithm is its subpackage, one line below and one ``conf/algo/<name>.yaml``.
"""

from __future__ import annotations

import functools
import importlib

from rl_cli.algorithms.spec import AlgorithmSpec, OffPolicyConfig

MODULES = (
    "rl_cli.algorithms.td3",
    "rl_cli.algorithms.sac",
    "rl_cli.algorithms.td7",
)

__all__ = ["MODULES", "AlgorithmSpec", "OffPolicyConfig", "algorithm", "algorithms"]


@functools.cache
def algorithms() -> dict[str, AlgorithmSpec]:
    """Every registered algorithm by its name."""
    specs = [importlib.import_module(module).SPEC for module in MODULES]
    return {spec.agent: spec for spec in specs}


@functools.cache
def _by_alias() -> dict[str, str]:
    return {alias: spec.agent for spec in algorithms().values() for alias in (spec.agent, *spec.aliases)}


def agent_name(saved: str) -> str | None:
    """The registry name for a name a config carries now or carried once (an old class path); None if unknown."""
    return _by_alias().get(saved)


def algorithm(agent: str) -> AlgorithmSpec:
    """The spec of a registered algorithm (KeyError for any other name: callers have validated it)."""
    return algorithms()[_by_alias()[agent]]
