"""Turn config mistakes (Hydra composition, OmegaConf typing, rl_cli range checks) into one readable line."""

from __future__ import annotations

import re

from hydra.errors import HydraException
from omegaconf.errors import OmegaConfBaseException

from rl_cli.schema import ConfigError

_NOISE_LINES = re.compile(r"^(object_type=|Config search path|provider=|Set the environment variable)")


def _chain(exc: BaseException) -> list[BaseException]:
    chain: list[BaseException] = []
    current: BaseException | None = exc
    while current is not None and current not in chain:
        chain.append(current)
        current = current.__cause__ or current.__context__
    return chain


def is_config_error(exc: BaseException) -> bool:
    return any(isinstance(e, ConfigError | OmegaConfBaseException | HydraException) for e in _chain(exc))


def format_config_error(exc: BaseException) -> str:
    """One line: the messages of the exception chain, without OmegaConf/Hydra boilerplate lines."""
    for e in _chain(exc):
        if isinstance(e, ConfigError):
            return str(e)
    parts: list[str] = []
    for e in _chain(exc):
        for line in str(e).splitlines():
            line = line.strip()
            if line and not _NOISE_LINES.match(line) and line not in parts:
                parts.append(line)
    return "; ".join(parts).replace("\t", "")
