"""Emulated hardware for the drivers of :mod:`vcmd.hal`, each also a process of its own.

* :mod:`.serial_board`: the serial_adc board's firmware on a pty
  (``python -m vcmd.hal.emulators.serial_board``);
* :mod:`.can402_drive`: CiA 402 current amplifiers on a CAN bus
  (``python -m vcmd.hal.emulators.can402_drive``, or in-process with ``emulate: true``);
* :mod:`.emulator_process`: what both do as processes (scheduling, JSON-line events).

Both put the ``sim`` plant (:mod:`vcmd.hal.plant`, :mod:`vcmd.hal.plant_config`) behind
their converters. The dependency runs one way: emulators import drivers (their options,
their protocol modules), drivers never import emulators (docs/architecture.md).
"""
