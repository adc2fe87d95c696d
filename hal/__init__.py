"""vcmd's hardware abstraction layer, installed as ``vcmd.hal``.

A *driver* is one device: a simulator, an ADC/DAC board, a CAN bus with its
drives. It serves one or more axes through named channels. The core needs
only :class:`~vcmd.hal.base.Driver`'s five calls: ``open``, ``read``,
``write``, ``disable`` and ``close``.

Drivers are looked up by name in :mod:`vcmd.hal.registry`, which imports them
lazily (as python-can does with its ``BACKENDS``), so importing this package
has no side effects and pulls in no optional dependency.
"""

__all__ = ["base", "registry"]
