"""The rocking table: a rigid 6-DOF table with a high-CG payload, driven 2-2-4, with its truth.

Everything here is NumPy and SciPy (``scipy.signal`` for the dynamics, ``scipy.spatial.
transform.Rotation`` for the attitude): it is the oracle the integration is judged by, so it
never calls quatd.

Frames and conventions (those of quatd and of the article):

* world frame: x, y horizontal, z up; gravity is (0, 0, -g) with g = 9.80665 m/s², so a
  DC-coupled accelerometer at rest reads +1 g up;
* the reference point O is the centre of the coupling ring on the table top (the point
  whose world X, Y, Z the controller controls); the payload's CG is ``cg_height`` above it;
* attitude (roll φ, pitch θ, yaw ψ) about body axes: R = Rx(φ) Ry(θ) Rz(ψ) = scipy
  ``Rotation.from_euler("XYZ", [φ, θ, ψ])`` (quatd ``order = "body"``), body → world.

Dynamics.  The generalised coordinates are q = (x, y, z, φ, θ, ψ): O's world displacement,
metres, and the three angles, radians.  The motion obeys ``M q̈ + C q̇ + K q = B u`` with the
rigid-body mass matrix about O (the payload's CG offset couples translation and rotation),
each actuator a spring-damper along its line (oil column) plus the force ``gain · u_j`` of
its drive ``u_j`` (volts), and the overturning stiffness ``-m g h`` of the high CG in roll
and pitch.  This linear model is what maps drives to a trajectory; the trajectory's
kinematics are then exact and nonlinear:

* truth: O's world acceleration a_O = q̈[:3] (m/s²; in g: / g), the attitude R(q[3:]), the
  body angular velocity ω_b = J(q) q̇[3:] and acceleration α_b = J q̈[3:] + J̇ q̇[3:], with
  J's columns Rz(ψ)ᵀRy(θ)ᵀ e_x, Rz(ψ)ᵀ e_y, e_z;
* sensor k at body position r_k reads specific force in its own (body) axes:
  f_k = Rᵀ (a_O − g_w) + α_b × r_k + ω_b × (ω_b × r_k), in g.

The actuators follow the article's satellite system: eight hydraulic actuators in a 2-2-4
arrangement (two along X, two along Y, four vertical) under a 2.1 m × 2.1 m platform; the
four triaxial control accelerometers sit on the coupling ring, 90° apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import signal
from scipy.spatial.transform import Rotation

G0 = 9.80665  #: standard gravity, m/s²


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass
class TableSpec:
    """The rocking table's parameters (SI units; positions in the table frame from O)."""

    table_mass: float = 2000.0          #: kg, the platform, CG at O
    table_size: float = 2.1             #: m, square platform side
    #: kg, the dummy mass (the article's: 2 800 kg of solid steel on a hollow cone)
    payload_mass: float = 4000.0
    cg_height: float = 3.0              #: m, the payload's CG above O (the article's 3 m)
    payload_gyration: tuple[float, float, float] = (1.0, 1.0, 0.7)  #: m, about its CG
    #: actuators: (attachment point, unit direction), 2 X, 2 Y, 4 Z (the article's 2-2-4)
    actuators: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
        ((-1.05, 0.7, 0.0), (1.0, 0.0, 0.0)), ((-1.05, -0.7, 0.0), (1.0, 0.0, 0.0)),
        ((0.7, -1.05, 0.0), (0.0, 1.0, 0.0)), ((-0.7, -1.05, 0.0), (0.0, 1.0, 0.0)),
        ((0.8, 0.8, -0.3), (0.0, 0.0, 1.0)), ((-0.8, 0.8, -0.3), (0.0, 0.0, 1.0)),
        ((-0.8, -0.8, -0.3), (0.0, 0.0, 1.0)), ((0.8, -0.8, -0.3), (0.0, 0.0, 1.0)),
    )
    #: N/m per horizontal actuator (oil column): stiff, so the table rocks about O
    horizontal_stiffness: float = 5.0e7
    #: N/m per vertical actuator: with the CG 3 m up, the rocking mode is at 2.0 Hz
    vertical_stiffness: float = 2.6e6
    #: modal damping, per mode in ascending frequency (rocking ×2, bounce, yaw, the two
    #: horizontal): the rocking modes lightly damped, the bounce as a servo-hydraulic
    #: table's vertical loop damps it
    damping_ratio: tuple[float, ...] = (0.02, 0.02, 0.20, 0.20, 0.20, 0.20)
    force_gain: float = 1.4e6             #: N per volt of drive, horizontal actuators
    actuator_hz: float = 10.0             #: Hz, each actuator's force loop bandwidth
    #: N per volt, vertical actuators: the table is soft vertically, so a smaller gain
    #: keeps the three directions' responses per volt within a factor of a few (a MIMO
    #: controller identifies a well-conditioned system)
    vertical_force_gain: float = 1.4e5
    #: the control accelerometers: four triaxials on the ring, 90° apart, in the table plane
    ring_radius: float = 0.8
    sensor_angles_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)

    @property
    def positions(self) -> np.ndarray:
        """(K, 3) sensor positions from O, metres, table frame."""
        a = np.radians(self.sensor_angles_deg)
        return np.stack([self.ring_radius * np.cos(a), self.ring_radius * np.sin(a),
                         np.zeros_like(a)], axis=1)

    @property
    def drives(self) -> int:
        return len(self.actuators)


@dataclass
class PlantMatrices:
    """Continuous model and its modes (made by ``matrices``)."""

    M: np.ndarray
    K: np.ndarray
    C: np.ndarray
    B: np.ndarray
    freqs_hz: np.ndarray
    shapes: np.ndarray


def matrices(spec: TableSpec) -> PlantMatrices:
    """Mass, stiffness, damping (modal, ``damping_ratio``) and drive matrices in q."""
    mt, mp, h = spec.table_mass, spec.payload_mass, spec.cg_height
    m = mt + mp
    a = spec.table_size
    it = mt * a * a / 12.0 * np.array([1.0, 1.0, 2.0])   # a thin square plate
    kx, ky, kz = spec.payload_gyration
    ip = mp * np.array([kx * kx, ky * ky, kz * kz])
    c = np.array([0.0, 0.0, mp * h / m])             # combined CG from O
    # inertia about O: each body's own, moved by the parallel-axis theorem
    io = np.diag(it) + np.diag(ip) + mp * (h * h * (np.eye(3) - np.diag([0.0, 0.0, 1.0])))
    M = np.zeros((6, 6))
    M[:3, :3] = m * np.eye(3)
    M[:3, 3:] = -m * _skew(c)
    M[3:, :3] = m * _skew(c)
    M[3:, 3:] = io
    K = np.zeros((6, 6))
    B = np.zeros((6, spec.drives))
    for j, (p, d) in enumerate(spec.actuators):
        p, d = np.asarray(p, float), np.asarray(d, float)
        aj = np.concatenate([d, np.cross(p, d)])      # generalised direction of the line
        k = spec.vertical_stiffness if abs(d[2]) > 0.5 else spec.horizontal_stiffness
        K += k * np.outer(aj, aj)
        B[:, j] = (spec.vertical_force_gain if abs(d[2]) > 0.5 else spec.force_gain) * aj
    # the high CG overturns: gravity's moment about O grows with the tilt
    K[3, 3] -= m * G0 * c[2]
    K[4, 4] -= m * G0 * c[2]
    w2, phi = _modes(M, K)
    if np.any(w2 <= 0):
        raise ValueError("the table is unstable: the actuators' stiffness does not hold the CG")
    # modal damping: C = M Φ diag(2 ζ ω) Φᵀ M with Φ mass-normalised (eigh's)
    zeta = np.broadcast_to(np.asarray(spec.damping_ratio, dtype=float), w2.shape)
    C = M @ phi @ np.diag(2.0 * zeta * np.sqrt(w2)) @ phi.T @ M
    return PlantMatrices(M, K, C, B, np.sqrt(w2) / (2 * np.pi), phi)


def _modes(M: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.linalg import eigh

    w2, phi = eigh(K, M)
    return w2, phi


@dataclass
class Discrete:
    """The model discretised, first-order hold (the DAC's drive is linear between samples).

    State x = (q, q̇, f, ḟ): each actuator's force follows its drive through its servo
    loop, a second-order low-pass (``actuator_hz``, damping 0.7), so the force, and with it
    q̈, is smooth.  Outputs: q, q̇ and q̈ (``C`` q̈ rows are the continuous model's, exact)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float
    states: int


def discretise(pm: PlantMatrices, rate_hz: float, actuator_hz: float) -> Discrete:
    """The model at ``rate_hz`` (``scipy.signal.cont2discrete``, first-order hold)."""
    minv = np.linalg.inv(pm.M)
    nd = pm.B.shape[1]
    ns = 12 + 2 * nd
    wa = 2 * np.pi * actuator_hz
    A = np.zeros((ns, ns))
    A[0:6, 6:12] = np.eye(6)
    A[6:12, 0:6] = -minv @ pm.K
    A[6:12, 6:12] = -minv @ pm.C
    A[6:12, 12:12 + nd] = minv @ pm.B                     # q̈ from the actuators' forces
    A[12:12 + nd, 12 + nd:] = np.eye(nd)                  # f' = ḟ
    A[12 + nd:, 12:12 + nd] = -wa * wa * np.eye(nd)       # f'' = ωa² (u − f) − 2ζωa ḟ
    A[12 + nd:, 12 + nd:] = -2 * 0.7 * wa * np.eye(nd)
    B = np.zeros((ns, nd))
    B[12 + nd:] = wa * wa * np.eye(nd)
    C = np.vstack([np.eye(12, ns), A[6:12]])
    D = np.zeros((18, nd))
    Ad, Bd, Cd, Dd, dt = signal.cont2discrete((A, B, C, D), 1.0 / rate_hz, method="foh")
    return Discrete(Ad, Bd, Cd, Dd, float(dt), ns)


def _jacobian(ang: np.ndarray) -> np.ndarray:
    """(N, 3, 3): ω_b = J(angles) · angle rates for R = Rx Ry Rz (scipy "XYZ")."""
    n = ang.shape[0]
    rz = Rotation.from_euler("z", ang[:, 2:3])
    ry = Rotation.from_euler("y", ang[:, 1:2])
    ex = np.tile([1.0, 0.0, 0.0], (n, 1))
    ey = np.tile([0.0, 1.0, 0.0], (n, 1))
    j = np.empty((n, 3, 3))
    j[:, :, 0] = rz.inv().apply(ry.inv().apply(ex))
    j[:, :, 1] = rz.inv().apply(ey)
    j[:, :, 2] = [0.0, 0.0, 1.0]
    return j


@dataclass
class Truth:
    """What the table did, sample by sample (world frame unless said)."""

    accel: np.ndarray    #: (N, 3) O's world acceleration, g (no gravity)
    angles: np.ndarray   #: (N, 3) roll, pitch, yaw, rad
    omega_b: np.ndarray  #: (N, 3) body angular velocity, rad/s
    alpha_b: np.ndarray  #: (N, 3) body angular acceleration, rad/s²
    alpha_w: np.ndarray  #: (N, 3) world angular acceleration, rad/s²


def kinematics(y: np.ndarray) -> Truth:
    """The truth from the model's outputs y = (q, q̇, q̈) (N, 18)."""
    q, qd, qdd = y[:, :6], y[:, 6:12], y[:, 12:18]
    ang, rate, racc = q[:, 3:], qd[:, 3:], qdd[:, 3:]
    j = _jacobian(ang)
    omega = np.einsum("nij,nj->ni", j, rate)
    # J̇ q̇ by a central difference of J along the motion (J is smooth; error ~1e-10)
    h = 1e-6
    jd = (_jacobian(ang + h * rate) - _jacobian(ang - h * rate)) / (2 * h)
    alpha = np.einsum("nij,nj->ni", j, racc) + np.einsum("nij,nj->ni", jd, rate)
    rot = Rotation.from_euler("XYZ", ang)
    return Truth(qdd[:, :3] / G0, ang.copy(), omega, alpha, rot.apply(alpha))


def sensors(truth: Truth, positions: np.ndarray) -> np.ndarray:
    """(N, K, 3) body-frame specific force of each triaxial, g (DC-coupled: +1 g up at rest)."""
    rot = Rotation.from_euler("XYZ", truth.angles)
    f_o = rot.inv().apply(truth.accel + np.array([0.0, 0.0, 1.0]))   # Rᵀ(a_O − g_w), g
    w = truth.omega_b[:, None, :]
    a = truth.alpha_b[:, None, :]
    r = positions[None, :, :]
    lever = (np.cross(a, r) + np.cross(w, np.cross(w, r))) / G0
    return f_o[:, None, :] + lever


@dataclass
class RockingTable:
    """The plant, stepped frame by frame: drives in, truth and sensors out."""

    spec: TableSpec = field(default_factory=TableSpec)
    rate_hz: float = 512.0

    def __post_init__(self) -> None:
        self.pm = matrices(self.spec)
        self.dm = discretise(self.pm, self.rate_hz, self.spec.actuator_hz)
        self.state = np.zeros(self.dm.states)
        self.positions = self.spec.positions

    def reset(self) -> None:
        self.state[:] = 0.0

    def step(self, drives: np.ndarray) -> tuple[Truth, np.ndarray]:
        """Advance by ``drives`` (N, n_drives) volts; the truth and the sensors of those N."""
        u = np.asarray(drives, dtype=float)
        _, y, x = signal.dlsim((self.dm.A, self.dm.B, self.dm.C, self.dm.D, self.dm.dt), u,
                               x0=self.state)
        # dlsim's x has the state at each sample; the next frame starts from A x[-1] + B u[-1]
        self.state = self.dm.A @ x[-1] + self.dm.B @ u[-1]
        truth = kinematics(np.atleast_2d(y))
        return truth, sensors(truth, self.positions)
