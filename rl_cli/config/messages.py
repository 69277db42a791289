"""Turn config mistakes (Hydra composition, OmegaConf typing, rl_cli range checks) into one readable line."""

from __future__ import annotations

import dataclasses

from hydra.errors import HydraException, OverrideParseException
from omegaconf.errors import OmegaConfBaseException

from rl_cli.errors import CheckpointError, ConfigError, RunDirError


def _chain(exc: BaseException) -> list[BaseException]:
    chain: list[BaseException] = []
    current: BaseException | None = exc
    while current is not None and current not in chain:
        chain.append(current)
        current = current.__cause__ or current.__context__
    return chain


def is_config_error(exc: BaseException) -> bool:
    return any(isinstance(e, ConfigError | RunDirError | OmegaConfBaseException | HydraException)
               for e in _chain(exc))


def _allowed_keys(exc: OmegaConfBaseException) -> str:
    """For an unknown key: the keys its schema does have."""
    schema = getattr(exc, "object_type", None)
    if "not in" not in str(exc) or not dataclasses.is_dataclass(schema):
        return ""
    names = [f.name for f in dataclasses.fields(schema) if not f.name.startswith("_")]
    return f" (allowed keys: {', '.join(names)})"


def _composition_message(text: str) -> str:
    """Hydra's 'Could not find' report lists the options one per tab-indented line; fold them into one."""
    lines = [line for line in text.splitlines() if line.strip()]
    head: list[str] = []
    options: list[str] = []
    for line in lines:
        if line.startswith("Config search path"):
            break
        if line.startswith(("\t", "    ")):
            options.append(line.strip())
        else:
            head.append(line.strip().removeprefix("In 'train': "))
    message = "; ".join(head)
    message = f"{message} {', '.join(options)}" if options else message
    if "Could not find 'hydra/launcher/" in message or "Could not find 'hydra/sweeper/" in message:
        message += " (launchers and the Optuna sweeper come with: pip install 'rl-cli[sweep]', Ray with 'rl-cli[ray]')"
    return message


def _override_parse_message(exc: OverrideParseException) -> str:
    """The override Hydra could not parse, named, with its grammar's reason. A value holding '=' (a sweep job's
    directory such as 0_seed=0, given to resume= or run=) is the common case: it parses once quoted."""
    lines = [line.strip() for line in exc.message.splitlines()
             if line.strip() and not line.startswith(("See https://", "Error parsing override"))]
    reason = "; ".join(line.split(" expecting {")[0] for line in lines) or "cannot be parsed"
    key, _, value = exc.override.partition("=")
    if "=" in value and not value.startswith(("'", '"')):
        return (f"{exc.override}: a value holding '=' needs quotes inside the argument: '{key}=\"{value}\"' "
                f"(Hydra's override grammar: {reason})")
    return f"{exc.override}: {reason} (Hydra's override grammar: https://hydra.cc/docs/advanced/override_grammar/basic)"


def _hydra_hint(chain: list[BaseException]) -> str:
    """Hydra's own advice on an override (e.g. 'To append to your config use +env.kwargs.foo=1'), kept."""
    for e in chain:
        for line in str(e).splitlines():
            if line.strip().startswith("To append to your config use"):
                return f" ({line.strip()})"
    return ""


def format_config_error(exc: BaseException) -> str:
    chain = _chain(exc)
    for e in chain:
        if isinstance(e, ConfigError | CheckpointError | RunDirError):
            return str(e)
    for e in chain:
        if isinstance(e, OverrideParseException):
            return _override_parse_message(e)
    for e in chain:
        key = getattr(e, "full_key", None)
        if isinstance(e, OmegaConfBaseException) and key:
            first = str(e).splitlines()[0].strip()
            allowed = _allowed_keys(e)  # a typed schema: '+key=' would be refused too, so no hint then
            return f"{key}: {first}{allowed or _hydra_hint(chain)}"
    return _composition_message(str(chain[0]))


def yaml_error_line(exc: BaseException) -> str | None:
    """A YAML file that does not parse (a --config-path config, a config group option): its file, line and column."""
    import yaml

    for error in _chain(exc):
        if isinstance(error, yaml.MarkedYAMLError):
            mark = error.problem_mark or error.context_mark
            where = f"{mark.name}:{mark.line + 1}:{mark.column + 1}" if mark is not None else "a YAML file"
            what = " ".join(part for part in (error.context, error.problem) if part)
            return f"error: {where}: not valid YAML ({what})"
    return None
