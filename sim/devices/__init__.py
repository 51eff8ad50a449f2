"""Emulated devices that speak the real wire protocols (``drivers/PROTOCOL.md``).

- `triggerbox`: trigger box model, served on a pty or TCP by `line`.
- `turntable`: stepper turntable model, same line conventions.
- `lights`: Modbus light controller served by pymodbus on TCP and RTU over a pty pair.
- `rig`: all of them started together (`EmulatedRig`), as `station rig selftest` uses them.

Each model also has an in-process backend (``Sim*``) implementing the `drivers` interface
without bytes, for contract tests and quick simulations.
"""
