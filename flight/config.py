"""Configuration: how the TOML-facing configs (flight.mission.config.MissionConfig,
flight.experiments.config.ExperimentConfig and SweepSpec, and the executors' RunOptions) are
read and validated, in one place.

Each config is a frozen dataclass whose fields carry a `Rule` (`setting(default, rule)`);
`validate(config)` in its __post_init__ checks and normalises every field (a TOML 3 for a
float field becomes 3.0, a list becomes a tuple) and raises ConfigError naming the field,
what it must be and what it got; `from_mapping` builds one from a parsed file, refusing
unknown keys by name. Every message is one line, for `bopomdp: error: ...`.

A rule is not pydantic's: pydantic would add a dependency (and its compiled core) to replace
about a hundred lines, its lax mode turns "3" into 3 where a wrong type must be refused, its
strict mode refuses the numpy integers experiments pass, and its error messages would need
rewriting into these one-liners anyway.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """A configuration that cannot be run: a bad value, an unknown key, an unreadable or
    malformed file, a run folder whose record does not fit (one-line message)."""


def is_int(value: Any) -> bool:
    """An integer (Python or numpy), not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def is_number(value: Any) -> bool:
    """A finite real number (Python or numpy), not a bool."""
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, bool) and math.isfinite(float(value)))


@dataclass(frozen=True)
class Rule:
    """What a field may hold: `test(value)` says whether it fits, `convert` normalises it,
    `what` says it in words ("a positive integer"); `message(name, value)`, if given, words
    the refusal instead of "<name> must be <what>, got <value>"."""

    what: str
    test: Callable[[Any], bool]
    convert: Callable[[Any], Any] = lambda v: v
    message: Callable[[str, Any], str] | None = None

    def check(self, name: str, value: Any) -> Any:
        """The value, normalised; ConfigError if it does not fit."""
        if not self.test(value):
            text = (self.message(name, value) if self.message is not None
                    else f"{name} must be {self.what}, got {value!r}")
            raise ConfigError(text)
        return self.convert(value)


def integer(low: int, what: str | None = None, high: int | None = None) -> Rule:
    """An integer >= low (and <= high: a limit of flight.limits, named in the refusal)."""
    words = {0: "a non-negative integer", 1: "a positive integer"}
    if what is None:
        what = words.get(low, f"an integer >= {low}")
        if high is not None:
            what += f", at most {high:,} (flight.limits)"
    return Rule(what, lambda v: is_int(v) and v >= low and (high is None or v <= high), int)


def number(low: float | None = None, strict: bool = False, what: str | None = None,
           high: float | None = None) -> Rule:
    """A finite number, >= low (> low when strict) and <= high (a limit of flight.limits,
    named in the refusal), converted to float."""
    if what is None:
        what = ("a finite number" if low is None
                else "a positive number" if (low == 0 and strict)
                else "a non-negative number" if low == 0
                else f"a number {'>' if strict else '>='} {low:g}")
        if high is not None:
            what += f", at most {high:g} (flight.limits)"
    return Rule(what, lambda v: (is_number(v) and (low is None or (v > low if strict
                                                                   else v >= low))
                                 and (high is None or v <= high)), float)


def one_of(names: Callable[[], Any] | tuple, kind: str | None = None) -> Rule:
    """One of `names` (a tuple, or a callable giving the names, for registries). With
    `kind` the refusal reads "unknown <kind> 'x': use one of a, b" (a registry's name);
    without, "<field> must be one of a, b, got 'x'"."""
    def listed() -> tuple:
        return tuple(names() if callable(names) else names)

    def message(name: str, value: Any) -> str:
        if kind is not None:
            return f"unknown {kind} {value!r}: use one of {', '.join(listed())}"
        return f"{name} must be one of {', '.join(listed())}, got {value!r}"

    return Rule("one of the names", lambda v: isinstance(v, str) and v in listed(),
                message=message)


def text(what: str = "a non-empty text") -> Rule:
    """A non-empty string."""
    return Rule(what, lambda v: isinstance(v, str) and bool(v))


def optional(rule: Rule) -> Rule:
    """None, or what `rule` allows."""
    def message(name: str, value: Any) -> str:
        if rule.message is not None:
            return rule.message(name, value)
        return f"{name} must be {rule.what} or left out, got {value!r}"

    return Rule(f"{rule.what} or none", lambda v: v is None or rule.test(v),
                lambda v: None if v is None else rule.convert(v), message)


def vector(length: int, item: Rule, what: str) -> Rule:
    """A tuple (or list) of `length` items each allowed by `item`, converted to a tuple."""
    return Rule(what, lambda v: (isinstance(v, (tuple, list)) and len(v) == length
                                 and all(item.test(x) for x in v)),
                lambda v: tuple(item.convert(x) for x in v))


def items(item: Rule, what: str, nonempty: bool = True, unique: bool = True) -> Rule:
    """A list (or tuple) of items each allowed by `item`: non-empty and without repeats
    unless said otherwise; converted to a tuple. Refusals name the offending item."""
    def test(v: Any) -> bool:
        return (isinstance(v, (tuple, list)) and (bool(v) or not nonempty)
                and all(item.test(x) for x in v)
                and (not unique or len({repr(item.convert(x)) for x in v}) == len(v)))

    def message(name: str, v: Any) -> str:
        if not isinstance(v, (tuple, list)) or (nonempty and not v):
            return f"{name} must be a non-empty list, got {v!r}"
        for x in v:
            if not item.test(x):
                if item.message is not None:
                    return item.message(name, x)
                return f"{name} must hold {what}, got {x!r}"
        return f"{name} lists a value twice: {list(v)!r}"

    return Rule(f"a list of {what}", test, lambda v: tuple(item.convert(x) for x in v), message)


def setting(default: Any, rule: Rule) -> Any:
    """A dataclass field with an (immutable) default and the rule it is validated by."""
    return field(default=default, metadata={"rule": rule})


def required(rule: Rule) -> Any:
    """A dataclass field without a default, validated by `rule`."""
    return field(metadata={"rule": rule})


def validate(config: Any) -> None:
    """Check and normalise every field of the frozen dataclass `config` that has a rule."""
    for f in fields(config):
        rule = f.metadata.get("rule")
        if rule is not None:
            object.__setattr__(config, f.name, rule.check(f.name, getattr(config, f.name)))


def known_keys(cls: type) -> list[str]:
    """The field names of a config class, sorted."""
    return sorted(f.name for f in fields(cls))


def reject_unknown(data: Mapping[str, Any], known: list[str] | tuple[str, ...], source: str,
                   what: str = "config key") -> None:
    """ConfigError naming the first key of `data` not in `known`."""
    for key in data:
        if key not in known:
            raise ConfigError(f"{source}: unknown {what} {key!r} (known keys: "
                              f"{', '.join(known)})")


def from_mapping(cls: type, data: Mapping[str, Any], source: str = "config",
                 **overrides: Any) -> Any:
    """A `cls` from a parsed file's mapping (from `source`), with `overrides` (those not
    None: command-line flags) over it. An unknown key is a ConfigError naming `source`; a
    bad value one naming the field."""
    reject_unknown(data, known_keys(cls), source)
    values = dict(data)
    values.update({k: v for k, v in overrides.items() if v is not None})
    return cls(**values)


# A config or sweep file is a few hundred bytes; reading at most this much keeps --config
# /dev/zero (or any endless stream) a one-line refusal rather than memory filling up.
MAX_CONFIG_BYTES = 1 << 20


def read_capped(path: str | Path, limit: int) -> bytes | None:
    """The bytes of the file at `path`, or None if it holds more than `limit`: one read of
    at most limit + 1 bytes, so an endless stream (/dev/zero) never fills memory and a pipe
    (`--config <(...)`) reads like a file. OSError if it cannot be opened or read."""
    with Path(path).open("rb") as fh:
        data = fh.read(limit + 1)
    return data if len(data) <= limit else None


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; ConfigError with a one-line message if unreadable, malformed or
    larger than MAX_CONFIG_BYTES (a pipe, `--config <(...)`, is read like a file)."""
    path = Path(path)
    try:
        data = read_capped(path, MAX_CONFIG_BYTES)
        if data is None:
            raise ConfigError(f"{path}: more than {MAX_CONFIG_BYTES >> 20} MiB: not a "
                              f"config file")
        return tomllib.loads(data.decode("utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {' '.join(str(exc).split())}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text TOML file") from None


def record_differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys where two JSON documents differ, with both values."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            out += record_differences(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')} ({a!r} recorded, {b!r} now)"]
