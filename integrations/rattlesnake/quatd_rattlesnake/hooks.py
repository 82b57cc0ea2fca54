"""How the ways in reach Rattlesnake 3.0.2's acquisition process.

3.0.2 has no hardware registry: ``AcquisitionProcess.initialize_data_acquisition`` picks
the backend by an integer (0 NI-DAQmx, 1 LAN-XI, 2 Data Physics, 4 Exodus, 5 state space,
6 SDynPy) and imports its class at that moment, from its module
(``from .state_space_virtual_hardware import StateSpaceAcquisition``).  The processes are
forked, so a class set on that module in the parent before they start is the one every
acquisition process uses.  ``install`` does that, with multiprocessing's ``fork`` start
method made explicit (a ``spawn`` child would import the module afresh and lose it).

Rattlesnake's development line has a hardware registry; once it is released the classes
here are registered by name instead, and the wrapping (``wrapper.wrap``,
``daemon.wrap``) does not change.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
from typing import Any

#: hardware index → (module, acquisition class, output class), as 3.0.2's if/elif has them
BACKENDS: dict[int, tuple[str, str, str]] = {
    0: ("nidaqmx_hardware_multitask", "NIDAQmxAcquisition", "NIDAQmxOutput"),
    1: ("lanxi_hardware_multiprocessing", "LanXIAcquisition", "LanXIOutput"),
    2: ("data_physics_hardware", "DataPhysicsAcquisition", "DataPhysicsOutput"),
    4: ("exodus_modal_solution_hardware", "ExodusAcquisition", "ExodusOutput"),
    5: ("state_space_virtual_hardware", "StateSpaceAcquisition", "StateSpaceOutput"),
    6: ("sdynpy_system_virtual_hardware", "SDynPySystemAcquisition", "SDynPySystemOutput"),
}
NAMES = {"nidaqmx": 0, "lanxi": 1, "data-physics": 2, "exodus": 4, "state-space": 5,
         "sdynpy": 6}


def backend_module(index: int, package: str = "rattlesnake.components") -> Any:
    """The module of hardware ``index`` (``package`` is ``components`` for a source
    checkout, whose launcher imports it as a top-level package)."""
    if index not in BACKENDS:
        raise ValueError(f"no Rattlesnake 3.0.2 hardware {index} (known: {sorted(BACKENDS)})")
    return importlib.import_module(f"{package}.{BACKENDS[index][0]}")


def install(index: int, acquisition: Any = None, output: Any = None,
            package: str = "rattlesnake.components",
            way: Any = None) -> tuple[Any, Any]:
    """Set the acquisition (and output) class of hardware ``index``; with ``way`` (a
    function of the backend class), the backend's own acquisition class is wrapped by it.
    Returns the classes now in place."""
    try:
        mp.set_start_method("fork")
    except RuntimeError:
        if mp.get_start_method() != "fork":
            raise RuntimeError("Rattlesnake's processes must be forked for the hook to "
                               f"reach them; the start method is {mp.get_start_method()!r}"
                               ) from None
    mod = backend_module(index, package)
    _, acq_name, out_name = BACKENDS[index]
    acq = acquisition if acquisition is not None else getattr(mod, acq_name)
    if way is not None:
        acq = way(acq)
    setattr(mod, acq_name, acq)
    if output is not None:
        setattr(mod, out_name, output)
    return getattr(mod, acq_name), getattr(mod, out_name)
