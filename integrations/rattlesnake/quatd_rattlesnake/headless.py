"""Rattlesnake 3.0.2's MIMO random vibration, run without its GUI.

Rattlesnake has no headless mode in 3.0.2, but its processes are plain functions that take
queues: this module starts them as ``rattlesnake.py`` does (the log, the acquisition, the
output, the streaming and the environment process, which forks its own spectral
processing, data analysis, signal generation and data collector), and then sends the
messages its GUI would send, in the GUI's order:

1. ``INITIALIZE_DATA_ACQUISITION`` (the channel table and sampling) to the environment,
   the acquisition and the output; ``INITIALIZE_ENVIRONMENT_PARAMETERS`` (the
   ``RandomVibrationMetadata``: specification, control law, transformations, system
   identification settings) to the environment;
2. ``SystemIdCommands.START_SYSTEM_ID``: noise, then the transfer functions; the run waits
   for ``COMPLETED_SYSTEM_ID`` and for the environment to say it has shut down;
3. the arm (``RUN_HARDWARE``) and ``START_CONTROL`` at 0 dB; control for ``control_s``;
   ``STOP_CONTROL``, the disarm (``STOP_HARDWARE``) and ``QUIT`` to every process.

A thread plays the GUI's part for the controller-communication queue (the environment's
``RUN_HARDWARE`` / ``STOP_HARDWARE`` / ``START_ENVIRONMENT`` / ``STOP_ENVIRONMENT`` go to
the acquisition and output as ``Ui.handle_controller_instructions`` sends them) and
another reads the GUI update queue: what Rattlesnake reports (its own RMS dB error per
control channel, the last response CPSD) is kept, and an ``error`` it would show in a
dialog fails the run with its text.  Rattlesnake's log is written to ``Rattlesnake.log`` in
the run's folder, as the GUI writes it.

The hardware is chosen by ``hooks.install`` before any process forks (multiprocessing's
``fork`` start method is set: the classes set on Rattlesnake's modules are inherited).
"""

from __future__ import annotations

import contextlib
import datetime
import multiprocessing as mp
import queue as pyqueue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


class RunError(RuntimeError):
    """The run failed; the message says where (and Rattlesnake's error text)."""


@dataclass
class RandomSettings:
    """MIMO random: sampling, specification, system identification and control."""

    sample_rate: int = 256
    samples_per_frame: int = 512         #: 0.5 Hz lines
    read_s: float = 0.5                  #: samples per read / write, seconds
    band_hz: tuple[float, float] = (1.0, 20.0)
    #: reference ASD, g²/Hz, per controlled direction (flat to ``knee_hz``, then -12 dB/oct
    #: in acceleration, as seismic and transport specifications fall)
    level_g2hz: tuple[float, float, float] = (0.03, 0.03, 0.03)
    knee_hz: float = 8.0
    frames_in_cpsd: int = 10
    cpsd_overlap: float = 0.5
    ramp_s: float = 1.0
    sysid_noise_averages: int = 4
    sysid_averages: int = 24
    sysid_level_v: float = 0.3
    control_s: float = 40.0
    control_law: str = ""                #: "file.py:function" ("" = the integration's own)
    control_law_type: int = 1            #: Rattlesnake: 0 function, 1 generator, 2 class
    control_parameters: str = ""
    #: 3 × 8: the controller's virtual drives X, Y, Z (both X actuators together, both Y,
    #: the four Z): the 3-DOF MIMO control of the translations
    virtual_drives: bool = True

    def frequencies(self) -> np.ndarray:
        df = self.sample_rate / self.samples_per_frame
        return np.arange(self.samples_per_frame // 2 + 1) * df

    def spectrum(self) -> np.ndarray:
        """(lines, 3, 3) the reference CPSD, g²/Hz, zero outside the band (uncorrelated)."""
        f = self.frequencies()
        inband = (f >= self.band_hz[0]) & (f <= self.band_hz[1])
        shape = np.where(f <= self.knee_hz, 1.0, (self.knee_hz / np.maximum(f, 1e-9)) ** 2)
        spec = np.zeros((f.size, 3, 3), dtype=complex)
        for i, lvl in enumerate(self.level_g2hz):
            spec[:, i, i] = np.where(inband, lvl * shape, 0.0)
        return spec


@dataclass
class Channels:
    """The channel table: four triaxials, the attitude, a status row, eight drives."""

    sensors: int = 4
    drives: int = 8

    def table(self) -> list[Any]:
        from rattlesnake.components.utilities import Channel

        def ch(node: str, direction: str, unit: str, ctype: str, feedback: str = "",
               fb_channel: str = "") -> Any:
            return Channel(node, direction, "", "", "", "1000", unit, "", "", "", "plant",
                           f"{node}{direction}", ctype, "-10", "10", "DC", "", "",
                           feedback or None, fb_channel or None, "", "")

        out = []
        for k in range(self.sensors):
            for d in ("X+", "Y+", "Z+"):
                out.append(ch(str(k + 1), d, "g", "Acceleration"))
        for d in ("RX+", "RY+", "RZ+"):
            out.append(ch("100", d, "deg", "Angle"))
        out.append(ch("300", "status", "bits", "Status"))
        for j in range(self.drives):
            out.append(ch(str(201 + j), "drive", "V", "Voltage", "plant", f"drive{j + 1}"))
        return out

    @property
    def control_indices(self) -> list[int]:
        return list(range(3 * self.sensors))

    @property
    def drive_indices(self) -> list[int]:
        return list(range(3 * self.sensors + 4, 3 * self.sensors + 4 + self.drives))

    def response_transformation(self) -> np.ndarray:
        """3 × 3K: X, Y, Z as the mean of the sensors' x, y, z (Rattlesnake's 4-triaxial
        kinematic matrix, its translation rows: 0.25 weights, no positions, no rotation)."""
        t = np.zeros((3, 3 * self.sensors))
        for k in range(self.sensors):
            for a in range(3):
                t[a, 3 * k + a] = 1.0 / self.sensors
        return t

    @staticmethod
    def drive_transformation() -> np.ndarray:
        """3 × 8: virtual X, Y, Z drives from the 2-2-4 actuators (Rattlesnake plays its
        pseudo-inverse: an X drive is split equally over both X actuators)."""
        t = np.zeros((3, 8))
        t[0, 0:2] = 0.5
        t[1, 2:4] = 0.5
        t[2, 4:8] = 0.25
        return t


@dataclass
class Report:
    """What Rattlesnake reported during control."""

    rms_db_error: list[np.ndarray] = field(default_factory=list)  #: per update, per channel
    last_response_cpsd: np.ndarray | None = None
    frequencies: np.ndarray | None = None
    control_updates: int = 0
    sysid_frf: np.ndarray | None = None
    errors: list[str] = field(default_factory=list)
    timeline: list[tuple[float, str]] = field(default_factory=list)
    trac: list[np.ndarray] = field(default_factory=list)  #: transient, per repetition
    iterations: int = 0
    #: transient: drives the control law computed (one per new repetition found, and one
    #: after the system identification)
    predictions: int = 0


def _log_writer(q: Any, path: Path, stop: threading.Event) -> None:
    with open(path, "w") as f:
        while not stop.is_set():
            try:
                out = q.get(timeout=0.2)
            except pyqueue.Empty:
                continue
            except (EOFError, OSError):
                break
            if out == "quit":
                break
            f.write(out)
            f.flush()


def log_line(q: Any, text: str) -> None:
    q.put(f"{datetime.datetime.now()}: quatd-rattlesnake -- {text}\n")


class HeadlessRandom:
    """One Rattlesnake MIMO random controller, its processes, and the GUI's part."""

    env = "Random"
    control_type = "RANDOM"

    def __init__(self, workdir: Path, hardware_file: Path, settings: RandomSettings,
                 channels: Channels | None = None) -> None:
        from rattlesnake.components.utilities import QueueContainer, VerboseMessageQueue

        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.hardware_file = Path(hardware_file)
        self.s = settings
        self.ch = channels or Channels()
        self.report = Report()
        self.t0 = time.monotonic()
        self.events: dict[str, threading.Event] = {
            k: threading.Event() for k in ("sysid_complete", "sysid_enabled",
                                           "control_enabled", "quit")}
        self.log_queue = mp.Queue()
        self._stop_log = threading.Event()
        self.log_path = self.workdir / "Rattlesnake.log"
        self._log_thread = threading.Thread(target=_log_writer, daemon=True,
                                            args=(self.log_queue, self.log_path,
                                                  self._stop_log))
        self._log_thread.start()
        v = VerboseMessageQueue
        lq = self.log_queue
        self.acquisition_active = mp.Value("i", 0)
        self.output_active = mp.Value("i", 0)
        self.qc = QueueContainer(
            v(lq, "Controller Communication Queue"), v(lq, "Acquisition Command Queue"),
            v(lq, "Output Command Queue"), v(lq, "Streaming Command Queue"), lq, mp.Queue(),
            mp.Queue(), mp.Queue(), {self.env: v(lq, self.env + " Command Queue")},
            {self.env: mp.Queue()}, {self.env: mp.Queue()})
        self.procs: list[mp.Process] = []

    # -- processes ------------------------------------------------------------------------
    def start(self) -> None:
        from rattlesnake.components import (
            ControlTypes,
            acquisition_process,
            all_environment_processes,
            output_process,
            streaming_process,
        )

        ctype = ControlTypes[self.control_type]
        envs = [[ctype, self.env]]
        qc = self.qc
        env_proc = mp.Process(
            target=all_environment_processes[ctype], name=f"rs-{self.env.lower()}",
            args=(self.env, qc.environment_command_queues[self.env], qc.gui_update_queue,
                  qc.controller_communication_queue, qc.log_file_queue,
                  qc.environment_data_in_queues[self.env],
                  qc.environment_data_out_queues[self.env], self.acquisition_active,
                  self.output_active))
        self.procs = [
            env_proc,
            mp.Process(target=acquisition_process, name="rs-acquisition",
                       args=(qc, envs, self.acquisition_active)),
            mp.Process(target=output_process, name="rs-output",
                       args=(qc, envs, self.output_active)),
            mp.Process(target=streaming_process, name="rs-streaming", args=(qc,)),
        ]
        for p in self.procs:
            p.start()
        for fn, name in ((self._controller_instructions, "rs-controller"),
                         (self._gui_updates, "rs-gui-updates")):
            threading.Thread(target=fn, name=name, daemon=True).start()

    def _controller_instructions(self) -> None:
        """The GUI's ``handle_controller_instructions``, headless."""
        from rattlesnake.components.utilities import GlobalCommands as G

        qc = self.qc
        while True:
            try:
                message, data = qc.controller_communication_queue.get("UI", timeout=0.5)
            except pyqueue.Empty:
                if self.events["quit"].is_set():
                    return
                continue
            except (EOFError, OSError):
                return
            if message == G.QUIT:
                return
            if message in (G.RUN_HARDWARE, G.STOP_HARDWARE):
                qc.acquisition_command_queue.put("UI", (message, data))
                qc.output_command_queue.put("UI", (message, data))
            elif message == G.START_ENVIRONMENT:
                qc.output_command_queue.put("UI", (message, data))
            elif message == G.STOP_ENVIRONMENT:
                qc.acquisition_command_queue.put("UI", (message, data))
            elif message == G.COMPLETED_SYSTEM_ID:
                self._mark("system identification complete")
                self.events["sysid_complete"].set()
            elif message in (G.STOP_STREAMING, G.START_STREAMING):
                qc.acquisition_command_queue.put("UI", (message, data))

    def _gui_updates(self) -> None:
        from rattlesnake.components.utilities import GlobalCommands as G

        r = self.report
        while True:
            try:
                item = self.qc.gui_update_queue.get(timeout=0.5)
            except pyqueue.Empty:
                if self.events["quit"].is_set():
                    return
                continue
            except (EOFError, OSError):
                return
            key, data = item
            if key == G.QUIT:
                return
            if key == "error":
                r.errors.append(f"{data[0]}: {data[1]}")
                continue
            if key != self.env:
                continue
            what, payload = data
            if what == "enable_system_id":
                self.events["sysid_enabled"].set()
            elif what == "enable_control":
                self.events["control_enabled"].set()
            elif what == "update_test_response_error_list":
                r.rms_db_error.append(np.asarray(payload[0], dtype=float))
            elif what == "control_update":
                r.control_updates += 1
                r.frequencies = np.asarray(payload[2])
                r.last_response_cpsd = np.asarray(payload[5])
            elif what == "sysid_update":
                r.sysid_frf = np.asarray(payload[3])
            elif what == "control_response_error_list":   # transient: TRAC per channel
                r.trac.append(np.asarray(payload, dtype=float))
            elif what == "control_predictions":           # transient: a drive computed
                r.predictions += 1

    def _mark(self, text: str) -> None:
        self.report.timeline.append((time.monotonic() - self.t0, text))
        log_line(self.log_queue, text)

    def _wait(self, event: str, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.events[event].wait(0.2):
                return
            self._check()
        raise RunError(f"{what}: not done within {timeout:g} s (Rattlesnake's log: "
                       f"{self.log_path})")

    def _check(self) -> None:
        if self.report.errors:
            raise RunError("Rattlesnake reported an error: " + self.report.errors[0])
        dead = [p.name for p in self.procs if p.exitcode not in (None, 0)]
        if dead:
            raise RunError(f"Rattlesnake process(es) {dead} died (log: {self.log_path})")

    # -- the GUI's steps ------------------------------------------------------------------
    def parameters(self) -> tuple[Any, Any]:
        from rattlesnake.components.random_vibration_sys_id_environment import (
            RandomVibrationMetadata,
        )
        from rattlesnake.components.utilities import DataAcquisitionParameters

        s, ch = self.s, self.ch
        channels = ch.table()
        read = round(s.sample_rate * s.read_s)
        daq = DataAcquisitionParameters(channels, s.sample_rate, read, read, 5,
                                        str(self.hardware_file), [self.env],
                                        np.ones((len(channels), 1), dtype=bool), 1, 1)
        spec = s.spectrum()
        nan = np.full((2, spec.shape[0], 3), np.nan)
        script, _, function = (s.control_law or "").rpartition(":")
        if not s.control_law:
            from quatd_rattlesnake import control_law

            script, function = control_law.__file__, "closed_loop_pseudoinverse"
        md = self.metadata(RandomVibrationMetadata, channels, spec, nan, script, function)
        self.sysid_settings(md)
        return daq, md

    def metadata(self, cls: Any, channels: list, spec: np.ndarray, nan: np.ndarray,
                 script: str, function: str) -> Any:
        s, ch = self.s, self.ch
        return cls(
            number_of_channels=len(channels), sample_rate=s.sample_rate,
            samples_per_frame=s.samples_per_frame, test_level_ramp_time=s.ramp_s,
            cola_window="Hann", cola_overlap=0.5, cola_window_exponent=0.5,
            update_tf_during_control=False, frames_in_cpsd=s.frames_in_cpsd,
            cpsd_window="Hann", cpsd_overlap=s.cpsd_overlap, allow_automatic_aborts=False,
            control_python_script=script, control_python_function=function,
            control_python_function_type=s.control_law_type,
            control_python_function_parameters=s.control_parameters,
            control_channel_indices=ch.control_indices,
            output_channel_indices=ch.drive_indices,
            specification_frequency_lines=s.frequencies(), specification_cpsd_matrix=spec,
            specification_warning_matrix=nan, specification_abort_matrix=nan.copy(),
            response_transformation_matrix=ch.response_transformation(),
            output_transformation_matrix=(ch.drive_transformation() if s.virtual_drives
                                          else None))

    def sysid_settings(self, md: Any) -> None:
        s = self.s
        md.sysid_frame_size = s.samples_per_frame
        md.sysid_averaging_type = "Linear"
        md.sysid_noise_averages = s.sysid_noise_averages
        md.sysid_averages = s.sysid_averages
        md.sysid_exponential_averaging_coefficient = 0.01
        md.sysid_estimator = "H1"
        md.sysid_level = s.sysid_level_v
        md.sysid_level_ramp_time = s.ramp_s
        md.sysid_signal_type = "Random"
        md.sysid_window = "Hann"
        md.sysid_overlap = 0.5
        md.sysid_burst_on = 0.5
        md.sysid_pretrigger = 0.05
        md.sysid_burst_ramp_fraction = 0.05

    def control_commands(self) -> tuple[tuple, tuple]:
        """The GUI's start (0 dB) and stop messages of this environment."""
        from rattlesnake.components.random_vibration_sys_id_environment import (
            RandomVibrationCommands,
        )

        return ((RandomVibrationCommands.START_CONTROL, 1.0),
                (RandomVibrationCommands.STOP_CONTROL, None))

    def control_phase(self) -> None:
        """Start control at 0 dB, control for ``control_s``, stop (the GUI's buttons)."""
        from rattlesnake.components.utilities import GlobalCommands as G

        env_q = self.qc.environment_command_queues[self.env]
        start, stop = self.control_commands()
        self._mark("start control at 0 dB")
        self.events["control_enabled"].clear()
        self.qc.controller_communication_queue.put("UI", (G.START_ENVIRONMENT, self.env))
        env_q.put("UI", start)
        end = time.monotonic() + self.s.control_s
        while time.monotonic() < end:
            time.sleep(0.2)
            self._check()
        self._mark("stop control")
        env_q.put("UI", stop)
        self._wait("control_enabled", 60, "the end of control")

    def run(self) -> Report:
        from rattlesnake.components.abstract_sysid_environment import SystemIdCommands
        from rattlesnake.components.utilities import GlobalCommands as G

        qc, s = self.qc, self.s
        daq, md = self.parameters()
        env_q = qc.environment_command_queues[self.env]
        env_daq = daq  # one environment using every channel: its table is the global one
        env_q.put("UI", (G.INITIALIZE_DATA_ACQUISITION, env_daq))
        indices = {self.env: list(range(len(daq.channel_list)))}
        qc.acquisition_command_queue.put("UI", (G.INITIALIZE_DATA_ACQUISITION, (daq, indices)))
        qc.output_command_queue.put("UI", (G.INITIALIZE_DATA_ACQUISITION, (daq, indices)))
        env_q.put("UI", (G.INITIALIZE_ENVIRONMENT_PARAMETERS, md))
        self._mark("system identification: noise, then transfer functions")
        env_q.put("UI", (SystemIdCommands.START_SYSTEM_ID, (md, None)))
        frame_s = s.samples_per_frame / s.sample_rate
        sysid_s = (s.sysid_noise_averages + s.sysid_averages + 6) * frame_s + 4 * s.ramp_s
        self._wait("sysid_complete", 30 + 2 * sysid_s, "system identification")
        self._wait("sysid_enabled", 30, "the end of system identification")
        self._mark("arm")
        qc.controller_communication_queue.put("UI", (G.RUN_HARDWARE, None))
        self.control_phase()
        qc.controller_communication_queue.put("UI", (G.STOP_HARDWARE, None))
        end = time.monotonic() + 20
        while self.acquisition_active.value and time.monotonic() < end:
            time.sleep(0.1)
        return self.report

    def quit(self, timeout: float = 15.0) -> None:
        """QUIT to every process (as the GUI's close), joined within ``timeout``; what
        does not end is left to ``processes.end_all``."""
        from rattlesnake.components.utilities import GlobalCommands as G

        qc = self.qc
        with contextlib.suppress(Exception):
            qc.environment_command_queues[self.env].put("UI", (G.QUIT, None))
            for q in (qc.acquisition_command_queue, qc.output_command_queue,
                      qc.streaming_command_queue):
                q.put("UI", (G.QUIT, None))
            qc.gui_update_queue.put((G.QUIT, None))
            qc.controller_communication_queue.put("UI", (G.QUIT, None))
        self.events["quit"].set()
        end = time.monotonic() + timeout
        for p in self.procs:
            p.join(max(0.1, end - time.monotonic()))
        self.log_queue.put("Program quitting, logging terminated.\n")
        time.sleep(0.3)
        self._stop_log.set()
        self._log_thread.join(2)


@dataclass
class TransientSettings(RandomSettings):
    """MIMO transient: a reference time history played repeatedly (Rattlesnake's
    "repeat"), each repetition corrected from the last by the control law."""

    period_s: float = 8.0                    #: the reference's length, seconds
    #: RMS of the reference per controlled direction, g
    rms_g: tuple[float, float, float] = (0.25, 0.25, 0.15)
    #: the reference's band: a seismic-like record, its energy at the table's rocking
    ref_band_hz: tuple[float, float] = (0.75, 6.0)
    seed: int = 7
    control_s: float = 60.0
    control_parameters: str = "0.7"          #: the control law's correction gain
    control_law_type: int = 1                #: the generator (its guard needs state)
    iterations: int = 4                      #: starts of control (the loop closes between)
    repetitions: int = 2                     #: the reference played this often per start

    def reference(self) -> np.ndarray:
        """(3, N) the reference accelerations, g: periodic random, its spectrum flat in
        ``ref_band_hz`` with raised-cosine edges and 40 dB down elsewhere, zero mean."""
        n = round(self.period_s * self.sample_rate)
        f = np.fft.rfftfreq(n, 1.0 / self.sample_rate)
        lo, hi = self.ref_band_hz
        shape = np.clip((f - lo * 0.7) / (0.3 * lo), 0, 1) * np.clip((hi * 1.3 - f)
                                                                     / (0.3 * hi), 0, 1)
        # a recorded motion is never exactly band-limited: a floor 40 dB down on every
        # line but DC (Rattlesnake 3.0.2's alignment divides by each line played)
        shape = np.maximum(np.sin(0.5 * np.pi * shape) ** 2, 1e-2)
        shape[0] = 0.0
        rng = np.random.default_rng(self.seed)
        out = np.empty((3, n))
        for a in range(3):
            x = np.fft.irfft(shape * np.exp(2j * np.pi * rng.random(f.size)), n)
            out[a] = x / np.sqrt(np.mean(x * x)) * self.rms_g[a]
        return out


class HeadlessTransient(HeadlessRandom):
    """Rattlesnake 3.0.2's MIMO transient, headless.

    In 3.0.2 the transient environment computes its next drive (the control law, from the
    last repetition it found in the data) while it plays, but plays the drive it started
    with until it is stopped; the next start plays the new one.  So the loop closes from
    run to run: ``iterations`` starts, each playing the reference ``repetitions`` times,
    then stopping, as a user of its GUI iterates."""

    env = "Transient"
    control_type = "TRANSIENT"

    def control_phase(self) -> None:
        from rattlesnake.components.utilities import GlobalCommands as G

        s = self.s
        assert isinstance(s, TransientSettings)
        env_q = self.qc.environment_command_queues[self.env]
        start, stop = self.control_commands()
        play_s = s.period_s * s.repetitions + 2 * s.ramp_s + 1.0
        for i in range(s.iterations):
            self._mark(f"iteration {i + 1}: start control at 0 dB")
            self.events["control_enabled"].clear()
            self.qc.controller_communication_queue.put("UI",
                                                       (G.START_ENVIRONMENT, self.env))
            done = self.report.predictions + s.repetitions
            env_q.put("UI", start)
            # stopped as soon as the control law has seen every repetition (as a user
            # stops when the last one has played), at the latest after play_s: the next
            # repetition has barely begun, so the ramp down holds little of it
            end = time.monotonic() + play_s
            while time.monotonic() < end and self.report.predictions < done:
                time.sleep(0.1)
                self._check()
            self._mark(f"iteration {i + 1}: stop control")
            env_q.put("UI", stop)
            self._wait("control_enabled", 60, f"the end of iteration {i + 1}")
            self.report.iterations = i + 1

    def control_commands(self) -> tuple[tuple, tuple]:
        from rattlesnake.components.transient_sys_id_environment import TransientCommands

        return ((TransientCommands.START_CONTROL, (1.0, True)),
                (TransientCommands.STOP_CONTROL, None))

    def parameters(self) -> tuple[Any, Any]:
        from rattlesnake.components.transient_sys_id_environment import TransientMetadata
        from rattlesnake.components.utilities import DataAcquisitionParameters

        s, ch = self.s, self.ch
        assert isinstance(s, TransientSettings)
        channels = ch.table()
        read = round(s.sample_rate * s.read_s)
        daq = DataAcquisitionParameters(channels, s.sample_rate, read, read, 5,
                                        str(self.hardware_file), [self.env],
                                        np.ones((len(channels), 1), dtype=bool), 1, 1)
        script, _, function = (s.control_law or "").rpartition(":")
        if not s.control_law:
            from quatd_rattlesnake import transient_law

            script, function = transient_law.__file__, "closed_loop_transient_generator"
        md = TransientMetadata(
            len(channels), s.sample_rate, s.reference(), s.ramp_s, script, function,
            s.control_law_type, s.control_parameters, ch.control_indices, ch.drive_indices,
            ch.response_transformation(),
            ch.drive_transformation() if s.virtual_drives else None)
        self.sysid_settings(md)
        return daq, md
