"""The simulated Modbus controller under the name it had before the driver folders:
``python -m quatd.drivers.modbus_sim`` is ``python -m quatd.drivers.modbus.controller``
(any map with ``--config FILE``; see that module)."""

from __future__ import annotations

from quatd.drivers.modbus.controller import ModbusController, main

__all__ = ["ModbusController", "main"]

if __name__ == "__main__":
    raise SystemExit(main())
