"""``quatd-rattlesnake gui``: Rattlesnake's own GUI, from the user's source checkout, with a
way in hooked into its acquisition.

Rattlesnake 3.0.2's launcher (``rattlesnake.py``) imports its package as the top-level
``components`` (``from components import ...``) and loads its ``components/*.ui`` files by
relative path; neither the wheel nor the sdist ships those files, so the GUI runs only from
a source checkout.  ``gui`` therefore:

1. finds the checkout's ``rattlesnake.py`` beside ``components/`` with every ``.ui`` file
   (in DIR, or DIR/src/rattlesnake), and refuses with a message naming what is missing;
2. loads and checks the integration's file (the way, quatd's table, the channel map);
3. makes the checkout the working directory, imports its ``components`` and sets, on the
   chosen hardware's module (``--hardware``, default ``state-space``), the backend's
   acquisition class wrapped by the way (``hooks.install(..., package="components")``),
   with multiprocessing's ``fork`` start method;
4. runs ``rattlesnake.py`` as ``__main__`` (any further arguments are passed to it, e.g.
   ``RANDOM`` to skip the control-type dialog).

Rattlesnake forks its acquisition process after that, so the acquisition it starts is the
wrapped one; in its channel table, choose the same hardware.  Give the accelerometer and
attitude channels the nodes and directions the integration's file names.
"""

from __future__ import annotations

import importlib
import os
import runpy
import sys
from pathlib import Path

#: every .ui file Rattlesnake 3.0.2's GUI loads (``components/environments.py``)
UI_FILES = ("combined_environments_controller.ui", "environment_selector.ui",
            "control_select.ui", "random_vibration_definition.ui",
            "random_vibration_prediction.ui", "random_vibration_run.ui",
            "system_identification.ui", "transformation_matrices.ui", "time_definition.ui",
            "time_run.ui", "transient_definition.ui", "transient_prediction.ui",
            "transient_run.ui", "modal_definition.ui", "modal_run.ui",
            "modal_acquisition_window.ui")


class SourceError(ValueError):
    """The folder is not a usable Rattlesnake source checkout (the message says why)."""


def find_source(folder: str | Path) -> Path:
    """The folder holding ``rattlesnake.py`` and ``components/`` with its .ui files."""
    base = Path(folder).expanduser().resolve()
    if not base.is_dir():
        raise SourceError(f"--rattlesnake-src {folder}: no such folder")
    for cand in (base, base / "src" / "rattlesnake"):
        if (cand / "rattlesnake.py").is_file() and (cand / "components").is_dir():
            missing = [u for u in UI_FILES if not (cand / "components" / u).is_file()]
            if missing:
                raise SourceError(
                    f"--rattlesnake-src {folder}: {cand / 'components'} has no "
                    f"{', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''} "
                    f"({len(missing)} of the {len(UI_FILES)} .ui files Rattlesnake's GUI "
                    "loads are missing). The rattlesnake-vibration-controller wheel and "
                    "sdist do not ship them: give a source checkout of Rattlesnake "
                    "(its repository at v3.0.x), whose components/ folder has them")
            return cand
    raise SourceError(f"--rattlesnake-src {folder}: no rattlesnake.py beside a components/ "
                      "folder (in it or in src/rattlesnake): give Rattlesnake's source "
                      "checkout")


def prepare(config: str | Path, source: str | Path, hardware: str = "state-space",
            record: str | None = None, plant: bool = False) -> tuple[Path, type]:
    """Steps 1-3 of the module doc; returns the launcher's path and the class installed.
    ``plant``: the state-space hardware is the rocking table (its hardware file a
    ``plant.toml``), wrapped like any backend."""
    from quatd_rattlesnake import daemon, hooks, wrapper
    from quatd_rattlesnake import hardware as plant_hw
    from quatd_rattlesnake.config import WayConfig

    src = find_source(source)
    cfg = WayConfig.load(config)
    if hardware not in hooks.NAMES:
        raise ValueError(f"--hardware: expected one of {sorted(hooks.NAMES)}, got "
                         f"{hardware!r}")
    os.chdir(src)
    if str(src) not in sys.path:
        sys.path.insert(0, str(src))
    importlib.import_module("components")

    def way(cls: type) -> type:
        if cfg.way == "daemon":
            return daemon.wrap(cls, cfg, record)
        return wrapper.wrap(cls, cfg, record)

    if plant and hardware != "state-space":
        raise ValueError("--plant replaces the state-space hardware: give --hardware "
                         "state-space")
    acq, _ = hooks.install(hooks.NAMES[hardware], package="components", way=way,
                           acquisition=plant_hw.PlantAcquisition if plant else None,
                           output=plant_hw.PlantOutput if plant else None)
    return src / "rattlesnake.py", acq


def launch(config: str | Path, source: str | Path, hardware: str = "state-space",
           args: list[str] | None = None, plant: bool = False) -> None:
    """Rattlesnake's GUI with the way hooked in (the module doc)."""
    launcher, acq = prepare(config, source, hardware, plant=plant)
    print(f"quatd-rattlesnake: {hardware} acquisition is {acq.__name__} "
          f"(quatd, {Path(config)}); starting {launcher}", flush=True)
    sys.argv = [str(launcher), *(args or [])]
    runpy.run_path(str(launcher), run_name="__main__")
