"""The adapt package's input error: a config value out of range, or a saved config this version
cannot read. A ValueError (callers that catch those keep working); the CLI prints it as one line
and exits 2, as it does the other packages' errors."""
import dataclasses


class ConfigError(ValueError):
    """A bad agent, job, monitor or hysteresis config."""


def strict_kwargs(cls, d, what: str) -> dict:
    """``d`` as keyword arguments of the dataclass ``cls``, refusing unknown keys (a file of
    another version fails loudly instead of losing a setting)."""
    if not isinstance(d, dict):
        raise ConfigError(f"{what}: expected an object, got {type(d).__name__}")
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ConfigError(f"{what}: unknown keys {unknown} (written by another version of rgbx?)")
    return dict(d)
