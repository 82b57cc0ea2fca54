"""The GUI launcher: its refusal without a source checkout, and its hook: Rattlesnake's
acquisition process, started as its GUI starts it (``rattlesnake.py`` imports the
checkout's package as ``components`` and forks ``acquisition_process``), gets the wrapper."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import rattlesnake

from quatd_rattlesnake.gui import UI_FILES

WHEEL = Path(rattlesnake.__file__).parent
EXE = Path(sys.executable).with_name("quatd-rattlesnake")


def checkout(tmp_path: Path, ui: bool) -> Path:
    """A folder laid out as Rattlesnake's source checkout: its launcher and components/
    (the installed modules, linked), with or without the GUI's .ui files."""
    src = tmp_path / "rattlesnake-src"
    comp = src / "components"
    comp.mkdir(parents=True)
    (src / "rattlesnake.py").write_bytes((WHEEL / "rattlesnake.py").read_bytes())
    for f in (WHEEL / "components").glob("*.py"):
        (comp / f.name).symlink_to(f)
    if ui:
        for name in UI_FILES:
            (comp / name).write_text("<ui version=\"4.0\"/>\n")
    return src


def run(args: list[str], cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    p = subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True,
                         env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    return subprocess.CompletedProcess(args, p.returncode, out, err)


@pytest.fixture
def way_file(tmp_path):
    from quatd_rattlesnake.closedloop import write_files
    from quatd_rattlesnake.headless import RandomSettings

    return write_files("in-process", tmp_path / "run", RandomSettings())


def test_gui_refuses_without_the_ui_files(tmp_path, way_file):
    src = checkout(tmp_path, ui=False)
    r = run([str(EXE), "gui", "--config", str(way_file["way"]), "--rattlesnake-src",
             str(src)], tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "combined_environments_controller.ui" in r.stderr
    assert f"16 of the {len(UI_FILES)} .ui files" in r.stderr
    assert "source checkout" in r.stderr


def test_gui_refuses_a_folder_without_rattlesnake(tmp_path, way_file):
    r = run([str(EXE), "gui", "--config", str(way_file["way"]), "--rattlesnake-src",
             str(tmp_path)], tmp_path)
    assert r.returncode == 2 and "no rattlesnake.py beside a components/" in r.stderr


HOOK = textwrap.dedent("""
    import multiprocessing as mp, sys, time, queue
    import numpy as np
    from quatd_rattlesnake import gui
    config, src, delivered = sys.argv[1:4]
    launcher, acq = gui.prepare(config, src, "state-space", record=delivered, plant=True)
    # what rattlesnake.py does, with the checkout's package imported as `components`
    from components import acquisition_process, ControlTypes, VerboseMessageQueue
    from components.utilities import (QueueContainer, DataAcquisitionParameters,
                                      GlobalCommands as G)
    from quatd_rattlesnake.headless import Channels
    assert sys.modules["components.state_space_virtual_hardware"].StateSpaceAcquisition is acq
    log = mp.Queue()
    v = lambda name: VerboseMessageQueue(log, name)
    env = "Random"
    qc = QueueContainer(v("c"), v("a"), v("o"), v("s"), log, mp.Queue(), mp.Queue(),
                        mp.Queue(), {env: v("e")}, {env: mp.Queue()}, {env: mp.Queue()})
    active = mp.Value("i", 0)
    proc = mp.Process(target=acquisition_process,
                      args=(qc, [[ControlTypes.RANDOM, env]], active))
    proc.start()
    chans = Channels().table()
    daq = DataAcquisitionParameters(chans, 256, 128, 128, 5, sys.argv[4], [env],
                                    np.ones((len(chans), 1), dtype=bool), 1, 1)
    qc.acquisition_command_queue.put("UI", (G.INITIALIZE_DATA_ACQUISITION,
                                            (daq, {env: list(range(len(chans)))})))
    qc.input_output_sync_queue.put((None, True))       # the output says it has started
    qc.acquisition_command_queue.put("UI", (G.RUN_HARDWARE, None))
    seen = []
    end = time.monotonic() + 30
    while len(seen) < 3 and time.monotonic() < end:
        try:
            key, data = qc.gui_update_queue.get(timeout=1)
        except queue.Empty:
            continue
        if key == "error":
            raise SystemExit(f"Rattlesnake error: {data}")
        if key == "monitor":
            seen.append(np.asarray(data))
    qc.acquisition_command_queue.put("UI", (G.STOP_HARDWARE, None))
    time.sleep(1.0)
    qc.acquisition_command_queue.put("UI", (G.QUIT, None))
    proc.join(20)
    print("MONITOR", " ".join(f"{x:.6f}" for x in seen[-1]))
    print("EXIT", proc.exitcode)
""")


def test_the_guis_acquisition_process_gets_the_wrapper(tmp_path, way_file):
    """The table at rest: the body-frame z channels read +1 g, the wrapped ones (world,
    gravity off) read 0; the wrapper's record is written by that forked process."""
    src = checkout(tmp_path, ui=True)
    delivered = tmp_path / "delivered.npz"
    script = tmp_path / "hook.py"
    script.write_text(HOOK)
    r = run([sys.executable, str(script), str(way_file["way"]), str(src), str(delivered),
             str(way_file["plant"])], tmp_path, timeout=90)
    assert r.returncode == 0, (r.stdout, r.stderr[-3000:])
    line = next(x for x in r.stdout.splitlines() if x.startswith("MONITOR"))
    peak = np.array([float(x) for x in line.split()[1:]])
    z_rows = [2, 5, 8, 11]
    assert np.all(peak[z_rows] < 1e-3), peak          # world-frame: gravity removed
    assert "EXIT 0" in r.stdout
    rec = np.load(delivered)
    assert rec["rows"].shape[1] == 12 and rec["rows"].shape[0] >= 3 * 128
    np.testing.assert_allclose(rec["rows"][:, z_rows], 0.0, atol=1e-3)
    assert not rec["status"].any()


def test_the_readmes_gui_command_refuses_a_missing_checkout(tmp_path, way_file):
    """The README's gui command, as written (its checkout is not on this machine): a
    clear refusal, exit 2."""
    import re
    import shlex

    text = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    line = next(x for x in re.findall(r"^quatd-rattlesnake gui .*$", text, re.M))
    argv = shlex.split(line)
    argv[argv.index("--config") + 1] = str(way_file["way"])
    r = run([str(EXE), *argv[1:]], tmp_path)
    assert r.returncode == 2 and "no such folder" in r.stderr, (r.stdout, r.stderr)
