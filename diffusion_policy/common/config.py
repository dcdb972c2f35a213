"""Config mappings (plain dicts or Hydra/OmegaConf nodes) -> the dataclasses that own them.

The one place that turns a config section into a dataclass and rejects unknown keys with one
line naming the section, the keys and the valid ones; it never validates values (owners do).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, TypeVar

T = TypeVar("T")


def to_plain_dict(d: Any) -> dict:
    """A mapping or OmegaConf node (resolved) as a plain dict; None -> {}."""
    if d is None:
        return {}
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(d, DictConfig):
            return dict(OmegaConf.to_container(d, resolve=True))
    except ImportError:
        pass
    return dict(d)


def check_keys(d: Mapping, valid, where: str) -> None:
    """Raise one line when ``d`` has keys outside ``valid``."""
    unknown = sorted(set(d) - set(valid))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; valid keys: "
                         f"{', '.join(sorted(valid))}")


def dataclass_from_dict(cls: type[T], d: Any, where: str) -> T:
    """``cls(**d)`` after rejecting keys that are not fields of ``cls``."""
    d = to_plain_dict(d)
    check_keys(d, {f.name for f in dataclasses.fields(cls)}, where)
    return cls(**d)


def dotlist_overrides(items, flag: str = "--cell", example: str = "rehang.profile=timed") -> dict:
    """``key=value`` pairs (dotted keys, YAML values), as a command line's repeatable ``flag``
    gives them, as one nested dict; a malformed pair is one line naming the flag."""
    from omegaconf import OmegaConf

    if not items:
        return {}
    try:
        return OmegaConf.to_container(OmegaConf.from_dotlist(list(items)), resolve=True)
    except Exception as e:  # noqa: BLE001 - one line naming the flag
        raise SystemExit(f"error: {flag} {' '.join(items)}: {e}; use key=value, e.g. "
                         f"{flag} {example}") from None
