"""Find a driver class by name, entry point or import path.

Three ways to name a driver in ``devices.NAME.driver``:

* a built-in name: ``sim``, ``serial_adc``, ``can402``;
* a name registered by another package in the ``vcmd.drivers`` entry-point group;
* an import path ``package.module:Class``.

Nothing is imported until a config asks for it, so a bench without python-can
never needs it installed.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from vcmd.errors import ConfigError

BUILTIN = {
    "sim": "vcmd.hal.sim:SimDriver",
    "serial_adc": "vcmd.hal.serial_adc:SerialAdcDriver",
    "can402": "vcmd.hal.can402:Can402Driver",
}


def available() -> list[str]:
    """Every driver name that can be used without an import path."""
    names = set(BUILTIN)
    names.update(ep.name for ep in entry_points(group="vcmd.drivers"))
    return sorted(names)


def _import(target: str, label: str):
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise ConfigError(f"driver {label!r}: an import path must look like 'package.module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        hint = ""
        if err.name in ("serial", "can", "canopen"):
            extra = "serial" if err.name == "serial" else "can"
            hint = f"; install it with: pip install 'vcmd[{extra}]'"
        raise ConfigError(f"driver {label!r} needs module {err.name!r}, which is not installed{hint}") from err
    try:
        cls = getattr(module, attr)
    except AttributeError:
        raise ConfigError(f"driver {label!r}: module {module_name!r} has no {attr!r}") from None
    from .base import Driver

    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise ConfigError(f"driver {label!r}: {target} is not a vcmd.hal.base.Driver subclass")
    return cls


def resolve_driver(name: str):
    """Return the driver class for ``name``; ConfigError if there is none."""
    if name in BUILTIN:
        return _import(BUILTIN[name], name)
    for ep in entry_points(group="vcmd.drivers"):
        if ep.name == name:
            return _import(ep.value, name)
    if ":" in name:
        return _import(name, name)
    raise ConfigError(f"unknown driver {name!r}; available: {', '.join(available())}, "
                      "or an import path 'package.module:Class'")
