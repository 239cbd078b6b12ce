"""The simulated vehicle's truth and sensors, shared by `make_tlog.py` (offline .tlog) and
`mock_vehicle.py` (live MAVLink), so the truth is simulated once.

Independent of the Rust code (numpy + stdlib only). All SI; world frame NED, body frame FRD,
quaternions (w, x, y, z) rotate body -> NED. Time `t` is the simulator's clock in seconds (boot
time for make_tlog, simulated time since start for the mock).

Truth
  - position: `legacy` p = [20 sin(2 pi t/60), 15 sin(2 pi t/45 + 0.7), 2 sin(2 pi t/30)] m;
    `sines` (manoeuvres): per horizontal axis three sinusoids with seeded periods in [6, 30] s
    whose acceleration amplitudes add up to `accel_amp_mps2` (vertical: 0.3 of it);
    `static`: at rest. Landed segments (`ground_s` > 0): the flight is multiplied by a smooth
    quintic window w(t) (0 on the ground, 1 in the air, ramps of `ramp_s`), and the altitude
    climbs to `alt_m` with the same window, so p, v, a stay analytic:
        p = w p_air - alt w e_D,  v = w' p_air + w v_air - alt w' e_D,
        a = w'' p_air + 2 w' v_air + w a_air - alt w'' e_D.
    Landed state (MAV_LANDED_STATE): ON_GROUND (w = 0), TAKEOFF (ramp up), IN_AIR (w = 1),
    LANDING (ramp down).
  - attitude: `sines` (legacy): ZYX yaw = 20 deg + heading_rate t + heading_amp sin(2 pi t/40),
    roll = tilt sin(2 pi t/20), pitch = tilt sin(2 pi t/27 + 0.5); `thrust` (a multirotor):
    body z along the thrust, z_b = (g - a)/|g - a|, x_b = y_c x z_b / |.| with
    y_c = [-sin yaw, cos yaw, 0], so the ZYX yaw is the commanded yaw exactly and the specific
    force in the body is [0, 0, -|g - a|].
  - body rates: w_b = 2 vec(q* (x) dq/dt), dq/dt by a central difference (h = 1 ms) of the
    true attitude, so the gyro carries the rates of the attitude (the slow error of a reported
    attitude, below, is not in the gyro: it is the attitude estimate's error, not motion).
  - specific force f_b = R_nb^T (a - g), g = [0, 0, 9.80665] m/s^2.

Accelerometer (one `ImuSensor` per IMU stream, each with its own noise)
  f_meas = f_b + b(t) + n, b a first-order Gauss-Markov bias about `bias` (sigma `bias_gm_sigma`,
  tau `bias_gm_tau`; constant when sigma = 0), n white of two-sided PSD S_v,j (m^2/s^3) per body
  axis j.
  - unfiltered (default): sample k at t_k is the point value of f_b + b plus the white noise
    averaged over the sample's span dt_k = t_k - t_{k-1}: N(0, S_v/dt_k) (the per-sample std
    sqrt(S_v rate) at a fixed rate);
  - band-limited (`imu_filter_hz` = C): f_meas runs at `internal_rate_hz` (white noise of
    per-sample std sqrt(S_v / dt_internal)) through a 2nd-order Butterworth low-pass (bilinear,
    pre-warped at C), and the IMU point-samples the filter output. Integrating those held samples
    over T gives a delta-v variance S_v T (1 + 2 sum_{m>=1} |H(m/dt)|^2) (Poisson summation;
    4.4x for C = 20 Hz sampled at 10 Hz), while the EKF, which integrates the full-rate
    delta velocity, sees S_v: the truth stays the sensor's S_v.

GPS (`GpsReceiver`): the state at t - `gps_latency_s` plus white noise (`pos_std`, `vel_std` per
axis), a Gauss-Markov velocity error (`gps_vel_gm_sigma`, `gps_vel_gm_tau`) and a slow
Gauss-Markov position error (`gps_pos_gm_sigma`, `gps_pos_gm_tau`); the accuracy fields claim
`acc_claim_factor` x the real std (h_acc = v_acc = F sqrt(pos_std^2 + pos_gm^2), vel_acc =
F sqrt(vel_std^2 + vel_gm^2)).

Attitude report (`AttitudeReporter`): the true attitude rotated by a slowly varying error,
q_rep = dq(e) (x) q_true, e a 3-axis Gauss-Markov rotation vector in NED (sigma
`attitude_error_deg` per axis, tau `attitude_error_tau_s`), so a tilt error leaks gravity into
the horizontal axes.

Gauss-Markov processes are stepped on their own grid (tau/100, at most 0.1 s) and read by linear
interpolation; every random stream has its own child of `np.random.SeedSequence(seed)`, so the
same seed gives the same truth whatever is sampled when.
"""

import math
from dataclasses import asdict, dataclass, field

import numpy as np

GRAVITY_MSS = 9.80665
G_NED = np.array([0.0, 0.0, GRAVITY_MSS])
# WGS-84
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

# MAV_LANDED_STATE
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4

# Child seed-sequence slots: fixed, so adding a stream never changes another's numbers.
_STREAM = {"manoeuvre": 0, "bias": 1, "gps_white": 2, "gps_vel_gm": 3, "gps_pos_gm": 4,
           "attitude_error": 5, "imu": 6}


@dataclass
class Effects:
    """Real-world effects (issue 10), each off by default."""

    gps_latency_s: float = 0.0
    gps_vel_gm_sigma: float = 0.0
    gps_vel_gm_tau: float = 1.0
    gps_pos_gm_sigma: float = 0.0
    gps_pos_gm_tau: float = 60.0
    acc_claim_factor: float = 1.0
    imu_filter_hz: float | None = None
    attitude_error_deg: float = 0.0
    attitude_error_tau_s: float = 30.0


@dataclass
class PhysicsConfig:
    """Everything that defines the truth; `to_json()` goes into the truth records."""

    s_v: list = field(default_factory=lambda: [1e-3, 1e-3, 2e-3])
    bias: list = field(default_factory=lambda: [0.02, -0.015, 0.03])
    bias_gm_sigma: float = 0.0
    bias_gm_tau: float = 300.0
    seed: int = 1
    manoeuvre: str = "legacy"
    accel_amp_mps2: float = 1.5
    attitude_model: str = "sines"
    heading_rate_dps: float = 3.0
    heading_amp_deg: float = 0.0
    tilt_deg: float = 10.0
    flight_start_s: float = 0.0
    flight_end_s: float = math.inf
    ground_s: float = 0.0
    ramp_s: float = 5.0
    alt_m: float = 10.0
    pos_std: float = 0.5
    vel_std: float = 0.1
    origin: list = field(default_factory=lambda: [30.2672, -97.7431, 150.0])
    internal_rate_hz: float = 2000.0
    effects: Effects = field(default_factory=Effects)

    def to_json(self):
        d = asdict(self)
        d["flight_end_s"] = None if math.isinf(self.flight_end_s) else self.flight_end_s
        return d


def add_physics_args(p, defaults=None):
    """Adds the physics and effect options shared by make_tlog.py and mock_vehicle.py."""
    d = asdict(PhysicsConfig())
    d.update(asdict(Effects()))
    d.update(defaults or {})
    g = p.add_argument_group("physics (sitl/physics.py)")
    g.add_argument("--s-v", type=float, nargs=3, default=d["s_v"], metavar=("X", "Y", "Z"),
                   help="true accelerometer white-noise PSD per body axis (two-sided, m^2/s^3)")
    g.add_argument("--bias", type=float, nargs=3, default=d["bias"], metavar=("X", "Y", "Z"),
                   help="accelerometer bias (mean of the Gauss-Markov bias) per body axis (m/s^2)")
    g.add_argument("--bias-gm-sigma", type=float, default=d["bias_gm_sigma"],
                   help="std of the bias's Gauss-Markov part (m/s^2; 0: constant bias)")
    g.add_argument("--bias-gm-tau", type=float, default=d["bias_gm_tau"], help="its time constant (s)")
    g.add_argument("--seed", type=int, default=d["seed"])
    g.add_argument("--manoeuvre", choices=["legacy", "sines", "static"], default=d["manoeuvre"],
                   help="trajectory: the original slow sinusoids, seeded manoeuvres, or at rest")
    g.add_argument("--accel-amp-mps2", type=float, default=d["accel_amp_mps2"],
                   help="peak horizontal acceleration of --manoeuvre sines (m/s^2)")
    g.add_argument("--attitude-model", choices=["sines", "thrust"], default=d["attitude_model"],
                   help="sines: independent roll/pitch sinusoids; thrust: a multirotor's tilt")
    g.add_argument("--heading-rate-dps", type=float, default=d["heading_rate_dps"])
    g.add_argument("--heading-amp-deg", type=float, default=d["heading_amp_deg"],
                   help="amplitude of a 40 s heading oscillation on top of the heading rate")
    g.add_argument("--tilt-deg", type=float, default=d["tilt_deg"], help="roll/pitch amplitude (sines)")
    g.add_argument("--ground-s", type=float, default=d["ground_s"],
                   help="time on the ground at the start and at the end of the flight (s)")
    g.add_argument("--ramp-s", type=float, default=d["ramp_s"], help="take-off / landing duration (s)")
    g.add_argument("--alt-m", type=float, default=d["alt_m"], help="flight altitude above take-off (m)")
    g.add_argument("--pos-std", type=float, default=d["pos_std"], help="feedback position noise std per axis (m)")
    g.add_argument("--vel-std", type=float, default=d["vel_std"], help="feedback velocity noise std per axis (m/s)")
    g.add_argument("--origin", type=float, nargs=3, default=d["origin"],
                   metavar=("LAT_DEG", "LON_DEG", "ALT_M"))
    g.add_argument("--internal-rate-hz", type=float, default=d["internal_rate_hz"],
                   help="rate at which a band-limited IMU's filter runs (Hz)")
    e = p.add_argument_group("real-world effects (each off by default)")
    e.add_argument("--gps-latency-s", type=float, default=d["gps_latency_s"],
                   help="GPS reports the state this long ago (s)")
    e.add_argument("--gps-vel-gm-sigma", type=float, default=d["gps_vel_gm_sigma"],
                   help="Gauss-Markov GPS velocity error std per axis (m/s)")
    e.add_argument("--gps-vel-gm-tau", type=float, default=d["gps_vel_gm_tau"], help="its time constant (s)")
    e.add_argument("--gps-pos-gm-sigma", type=float, default=d["gps_pos_gm_sigma"],
                   help="slow Gauss-Markov GPS position error std per axis (m)")
    e.add_argument("--gps-pos-gm-tau", type=float, default=d["gps_pos_gm_tau"], help="its time constant (s)")
    e.add_argument("--acc-claim-factor", type=float, default=d["acc_claim_factor"],
                   help="h_acc/v_acc/vel_acc report this factor times the real std")
    e.add_argument("--imu-filter-hz", type=float, default=d["imu_filter_hz"],
                   help="2nd-order Butterworth low-pass cutoff ahead of the IMU sampling (Hz)")
    e.add_argument("--attitude-error-deg", type=float, default=d["attitude_error_deg"],
                   help="std per axis of a slowly varying error in the reported attitude (deg)")
    e.add_argument("--attitude-error-tau-s", type=float, default=d["attitude_error_tau_s"],
                   help="its time constant (s)")
    return p


def check_physics_args(p, a):
    """Refuses impossible physics options with the parser's error (exit 2)."""
    if any(s < 0 for s in a.s_v) or a.pos_std < 0 or a.vel_std < 0:
        p.error("noise levels must be non-negative")
    for name in ("bias_gm_tau", "gps_vel_gm_tau", "gps_pos_gm_tau", "attitude_error_tau_s",
                 "internal_rate_hz"):
        if getattr(a, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be positive")
    for name in ("bias_gm_sigma", "gps_vel_gm_sigma", "gps_pos_gm_sigma", "attitude_error_deg",
                 "gps_latency_s", "ground_s", "ramp_s", "accel_amp_mps2"):
        if getattr(a, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be non-negative")
    if a.acc_claim_factor <= 0:
        p.error("--acc-claim-factor must be positive")
    if a.imu_filter_hz is not None and not 0 < a.imu_filter_hz < a.internal_rate_hz / 2:
        p.error("--imu-filter-hz must be in (0, internal rate / 2)")


def config_from_args(a, flight_start_s, flight_end_s):
    eff = Effects(**{k: getattr(a, k) for k in asdict(Effects())})
    return PhysicsConfig(
        s_v=list(a.s_v), bias=list(a.bias), bias_gm_sigma=a.bias_gm_sigma, bias_gm_tau=a.bias_gm_tau,
        seed=a.seed, manoeuvre=a.manoeuvre, accel_amp_mps2=a.accel_amp_mps2,
        attitude_model=a.attitude_model, heading_rate_dps=a.heading_rate_dps,
        heading_amp_deg=a.heading_amp_deg, tilt_deg=a.tilt_deg, flight_start_s=flight_start_s,
        flight_end_s=flight_end_s, ground_s=a.ground_s, ramp_s=a.ramp_s, alt_m=a.alt_m,
        pos_std=a.pos_std, vel_std=a.vel_std, origin=list(a.origin),
        internal_rate_hz=a.internal_rate_hz, effects=eff)


# ---------------------------------------------------------------- small math helpers

def euler_to_quat(roll, pitch, yaw):
    """ZYX Euler (rad) -> unit quaternions (N x 4, w x y z) body -> NED."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=1)


def quat_mul(a, b):
    """Hamilton product of quaternion arrays (N x 4)."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=1)


def quat_conj(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_rot(q):
    """R_nb (N x 3 x 3) of unit quaternions (w x y z)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((len(q), 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quat_to_euler(q):
    """ZYX roll, pitch, yaw (rad) of unit quaternions."""
    r = quat_to_rot(q)
    return (np.arctan2(r[:, 2, 1], r[:, 2, 2]), -np.arcsin(np.clip(r[:, 2, 0], -1, 1)),
            np.arctan2(r[:, 1, 0], r[:, 0, 0]))


def rotvec_to_quat(e):
    """Rotation vectors (N x 3, rad) -> unit quaternions."""
    ang = np.linalg.norm(e, axis=1)
    half = ang / 2
    s = np.where(ang > 1e-12, np.sin(half) / np.where(ang > 1e-12, ang, 1.0), 0.5)
    return np.column_stack([np.cos(half), e * s[:, None]])


def ned_to_geodetic(ned, origin):
    """Exact WGS-84: local NED offsets (N x 3, m) at origin (lat deg, lon deg, h m) -> lat, lon, h."""
    lat0, lon0, h0 = math.radians(origin[0]), math.radians(origin[1]), origin[2]
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    n0 = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    ecef0 = np.array([(n0 + h0) * cl * co, (n0 + h0) * cl * so, (n0 * (1.0 - WGS84_E2) + h0) * sl])
    # Columns: north, east, down unit vectors in ECEF.
    r = np.array([[-sl * co, -so, -cl * co],
                  [-sl * so, co, -cl * so],
                  [cl, 0.0, -sl]])
    ecef = ecef0 + ned @ r.T
    x, y, z = ecef[:, 0], ecef[:, 1], ecef[:, 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(6):  # converges to < 1e-12 rad in 3-4 iterations near the surface
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    h = p / np.cos(lat) - n
    return np.degrees(lat), np.degrees(lon), h


def butterworth2(cutoff_hz, rate_hz):
    """2nd-order Butterworth low-pass (bilinear transform pre-warped at the cutoff):
    (b0, b1, b2), (a1, a2) of y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1] - a2 y[n-2]."""
    k = math.tan(math.pi * cutoff_hz / rate_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    return (b0, 2.0 * b0, b0), (2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm)


def impulse_response(b, a, tol=1e-13, max_len=1 << 18):
    """The filter's impulse response, truncated where its tail falls below tol (relative)."""
    h = []
    x1 = x2 = y1 = y2 = 0.0
    peak = 0.0
    for n in range(max_len):
        x0 = 1.0 if n == 0 else 0.0
        y0 = b[0] * x0 + b[1] * x1 + b[2] * x2 - a[0] * y1 - a[1] * y2
        h.append(y0)
        x2, x1, y2, y1 = x1, x0, y1, y0
        peak = max(peak, abs(y0))
        if n > 16 and abs(y0) < tol * peak and abs(y1) < tol * peak:
            break
    return np.array(h)


# ---------------------------------------------------------------- random processes

class GaussMarkov:
    """First-order Gauss-Markov process (N axes), stationary from its first node:
    x_{k+1} = phi x_k + sqrt(1 - phi^2) sigma w_k, phi = exp(-step/tau), read by linear
    interpolation between nodes spaced `step` = min(tau/100, 0.1 s)."""

    def __init__(self, sigma, tau_s, rng, t0=-1.0, axes=3):
        self.sigma = np.broadcast_to(np.asarray(sigma, float), (axes,)).copy()
        self.tau = float(tau_s)
        self.step = min(self.tau / 100.0, 0.1)
        self.phi = math.exp(-self.step / self.tau)
        self.rng = rng
        self.t0 = t0
        # Nodes in a buffer that doubles when full: a live vehicle extends it every tick, so
        # growth must not copy the whole history each time.
        self.buf = np.empty((1024, axes))
        self.buf[0] = rng.standard_normal(axes) * self.sigma
        self.n = 1

    @property
    def nodes(self):
        return self.buf[: self.n]

    def _extend(self, t_max):
        need = int(math.ceil((t_max - self.t0) / self.step)) + 2
        if need <= self.n:
            return
        if need > len(self.buf):
            grown = np.empty((max(need, 2 * len(self.buf)), self.buf.shape[1]))
            grown[: self.n] = self.buf[: self.n]
            self.buf = grown
        # x_k = phi^k (x_0 + sum_{j<=k} phi^-j e_j) per block; phi^-n stays below e^30.
        block = max(1, int(30 * self.tau / self.step))
        while self.n < need:
            k_n = min(need - self.n, block)
            e = self.rng.standard_normal((k_n, len(self.sigma))) * self.sigma * math.sqrt(1 - self.phi ** 2)
            k = np.arange(1, k_n + 1)[:, None]
            self.buf[self.n:self.n + k_n] = self.phi ** k * (self.buf[self.n - 1]
                                                             + np.cumsum(self.phi ** (-k) * e, axis=0))
            self.n += k_n

    def at(self, t):
        t = np.asarray(t, float)
        if len(t) == 0:
            return np.zeros((0, len(self.sigma)))
        self._extend(float(np.max(t)))
        u = (np.maximum(t, self.t0) - self.t0) / self.step
        i = np.floor(u).astype(np.int64)
        f = (u - i)[:, None]
        out = self.nodes[i] * (1 - f) + self.nodes[i + 1] * f
        return out


# ---------------------------------------------------------------- the vehicle

def _smoothstep(x):
    """Quintic smoothstep s(x) and its first two derivatives (x clipped to [0, 1])."""
    x = np.clip(x, 0.0, 1.0)
    return (x ** 3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2,
            60 * x * (1 - x) * (1 - 2 * x))


class Vehicle:
    """The truth: kinematics, attitude, body rates, specific force and landed state at any time."""

    def __init__(self, cfg: PhysicsConfig):
        self.cfg = cfg
        self.seeds = np.random.SeedSequence(cfg.seed).spawn(len(_STREAM) + 4)
        rng = self.rng("manoeuvre")
        if cfg.manoeuvre == "legacy":
            self.amp = np.array([[20.0], [15.0], [2.0]])
            self.w = 2 * np.pi / np.array([[60.0], [45.0], [30.0]])
            self.ph = np.array([[0.0], [0.7], [0.0]])
        elif cfg.manoeuvre == "sines":
            periods = rng.uniform(6.0, 30.0, (3, 3))
            periods[2] = rng.uniform(8.0, 20.0, 3)
            self.w = 2 * np.pi / periods
            acc_amp = np.array([[cfg.accel_amp_mps2 / 3]] * 2 + [[0.3 * cfg.accel_amp_mps2 / 3]])
            self.amp = acc_amp / self.w ** 2
            self.ph = rng.uniform(0, 2 * np.pi, (3, 3))
        else:
            self.amp = np.zeros((3, 1))
            self.w = np.ones((3, 1))
            self.ph = np.zeros((3, 1))
        self.bias_gm = GaussMarkov(cfg.bias_gm_sigma, cfg.bias_gm_tau, self.rng("bias"))

    def rng(self, name, k=0):
        return np.random.default_rng(self.seeds[_STREAM[name]] if k == 0 else
                                     np.random.SeedSequence([self.cfg.seed, _STREAM[name], k]))

    # --- flight window (landed segments)
    def _window(self, t):
        c = self.cfg
        if c.ground_s <= 0:
            one = np.ones_like(t)
            return one, np.zeros_like(t), np.zeros_like(t)
        up0, ramp = c.flight_start_s + c.ground_s, c.ramp_s
        s1, d1, dd1 = _smoothstep((t - up0) / ramp)
        if math.isinf(c.flight_end_s):
            return s1, d1 / ramp, dd1 / ramp ** 2
        down0 = c.flight_end_s - c.ground_s - ramp
        s2, d2, dd2 = _smoothstep((t - down0) / ramp)
        return s1 - s2, (d1 - d2) / ramp, (dd1 - dd2) / ramp ** 2

    def landed_state(self, t):
        c = self.cfg
        t = np.asarray(t, float)
        if c.ground_s <= 0:
            return np.full(len(t), LANDED_IN_AIR)
        up0 = c.flight_start_s + c.ground_s
        down1 = c.flight_end_s - c.ground_s
        st = np.full(len(t), LANDED_IN_AIR)
        st[(t >= up0) & (t < up0 + c.ramp_s)] = LANDED_TAKEOFF
        st[(t >= down1 - c.ramp_s) & (t < down1)] = LANDED_LANDING
        st[(t < up0) | (t >= down1)] = LANDED_ON_GROUND
        return st

    def kinematics(self, t):
        """NED position (m), velocity (m/s), acceleration (m/s^2) at times t (N,)."""
        t = np.asarray(t, float)
        arg = t[:, None, None] * self.w[None] + self.ph[None]  # N x 3 x K
        pa = (self.amp * np.sin(arg)).sum(-1)
        va = (self.amp * self.w * np.cos(arg)).sum(-1)
        aa = (-self.amp * self.w ** 2 * np.sin(arg)).sum(-1)
        if self.cfg.ground_s <= 0:
            return pa, va, aa
        w, dw, ddw = (x[:, None] for x in self._window(t))
        e_d = np.array([0.0, 0.0, 1.0])
        h = self.cfg.alt_m
        pos = w * pa - h * w * e_d
        vel = dw * pa + w * va - h * dw * e_d
        acc = ddw * pa + 2 * dw * va + w * aa - h * ddw * e_d
        return pos, vel, acc

    def euler(self, t):
        """ZYX roll, pitch, yaw (rad; yaw unwrapped) of the true attitude."""
        c = self.cfg
        t = np.asarray(t, float)
        yaw = math.radians(20.0) + math.radians(c.heading_rate_dps) * t \
            + math.radians(c.heading_amp_deg) * np.sin(2 * np.pi * t / 40.0)
        if c.attitude_model == "sines":
            tilt = math.radians(c.tilt_deg)
            if c.ground_s > 0:
                tilt = tilt * self._window(t)[0]  # level on the ground
            return tilt * np.sin(2 * np.pi * t / 20.0), tilt * np.sin(2 * np.pi * t / 27.0 + 0.5), yaw
        _, _, acc = self.kinematics(t)
        z_b = G_NED - acc
        z_b /= np.linalg.norm(z_b, axis=1)[:, None]
        y_c = np.column_stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)])
        x_b = np.cross(y_c, z_b)
        x_b /= np.linalg.norm(x_b, axis=1)[:, None]
        # R = Rz(yaw) Ry(pitch) Rx(roll): x_b = [c(y)c(p), s(y)c(p), -s(p)], R[2,1:] = c(p)[s(r), c(r)]
        y_b = np.cross(z_b, x_b)
        pitch = -np.arcsin(np.clip(x_b[:, 2], -1, 1))
        roll = np.arctan2(y_b[:, 2], z_b[:, 2])
        return roll, pitch, yaw

    def attitude(self, t):
        return euler_to_quat(*self.euler(t))

    def body_rates(self, t, h=1e-3):
        """Body rates (rad/s, FRD) of the attitude: 2 vec(q* (x) (q(t+h) - q(t-h)) / 2h)."""
        t = np.asarray(t, float)
        q = self.attitude(t)
        dq = (self.attitude(t + h) - self.attitude(t - h)) / (2 * h)
        return 2.0 * quat_mul(quat_conj(q), dq)[:, 1:]

    def specific_force(self, t):
        """f_b = R_nb^T (a - g) (m/s^2, body FRD) and R_nb."""
        _, _, acc = self.kinematics(t)
        r = quat_to_rot(self.attitude(t))
        return np.einsum("nji,nj->ni", r, acc - G_NED), r

    def accel_bias(self, t):
        return np.asarray(self.cfg.bias, float) + (self.bias_gm.at(t) if self.cfg.bias_gm_sigma > 0
                                                    else 0.0)

    # --- sensors
    def imu_sensor(self, k=0):
        return ImuSensor(self, self.rng("imu", k + 1))

    def gps_receiver(self):
        return GpsReceiver(self)

    def attitude_reporter(self):
        return AttitudeReporter(self)

    # --- what the truth implies
    def imu_delta_v_variance_factor(self, imu_rate_hz):
        """1 + 2 sum_{m>=1} |H(m rate)|^2 of the digital filter (1 without one): the delta-v
        variance of integrated samples relative to S_v T (Poisson summation)."""
        fc = self.cfg.effects.imu_filter_hz
        if fc is None:
            return 1.0
        fs = self.cfg.internal_rate_hz
        m = np.arange(1, int(fs / 2 // imu_rate_hz) + 1)
        f = m * imu_rate_hz
        ratio = np.tan(np.pi * f / fs) / math.tan(math.pi * fc / fs)
        h2 = 1.0 / (1.0 + ratio ** 4)
        h2[np.isclose(f, fs / 2)] *= 0.5  # the Nyquist alias is counted once, not twice
        return float(1.0 + 2.0 * h2.sum())


class ImuSensor:
    """One accelerometer + gyro, sampled at the caller's times (non-decreasing across calls)."""

    def __init__(self, vehicle, rng):
        self.v = vehicle
        self.rng = rng
        self.s_v = np.asarray(vehicle.cfg.s_v, float)
        self.t_prev = None
        fc = vehicle.cfg.effects.imu_filter_hz
        self.filtered = fc is not None
        if self.filtered:
            self.fs = vehicle.cfg.internal_rate_hz
            b, a = butterworth2(fc, self.fs)
            self.h = impulse_response(b, a)
            self.k_next = None  # next internal index to generate
            self.tail = None  # last len(h)-1 unfiltered internal samples
            self.buf_k0 = 0  # internal index of buf[0]
            self.buf = np.zeros((0, 3))

    def per_sample_variance(self, rate_hz):
        """Per-axis variance of one sample's noise (m^2/s^4) at a fixed rate."""
        if not self.filtered:
            return self.s_v * rate_hz
        return self.s_v * self.fs * float(np.sum(self.h ** 2))

    def grid(self, t):
        """The sample times the sensor can take: the internal grid when filtered."""
        t = np.asarray(t, float)
        return np.round(t * self.fs) / self.fs if self.filtered else t

    def _generate_to(self, k_first, k_end):
        if self.k_next is None:
            self.k_next = k_first
            self.buf_k0 = self.k_next
            # Start the filter in its steady state for the truth at the first sample.
            k = np.arange(self.k_next - len(self.h) + 1, self.k_next)
            self.tail = self._unfiltered(k)
        if k_end <= self.k_next:
            return
        k = np.arange(self.k_next, k_end)
        x = self._unfiltered(k)
        xx = np.vstack([self.tail, x])
        n = len(xx) + len(self.h) - 1
        nfft = 1 << int(math.ceil(math.log2(n)))
        hf = np.fft.rfft(self.h, nfft)
        y = np.fft.irfft(np.fft.rfft(xx, nfft, axis=0) * hf[:, None], nfft, axis=0)
        y = y[len(self.tail):len(xx)]
        self.tail = xx[-(len(self.h) - 1):]
        keep_from = max(0, len(self.buf) - int(5 * self.fs))  # keep ~5 s of output
        self.buf = np.vstack([self.buf[keep_from:], y])
        self.buf_k0 += keep_from
        self.k_next = k_end

    def _unfiltered(self, k):
        t = k / self.fs
        f, _ = self.v.specific_force(t)
        return f + self.v.accel_bias(t) + self.rng.standard_normal((len(k), 3)) * np.sqrt(self.s_v * self.fs)

    def sample(self, t):
        """Accelerometer (m/s^2) and gyro (rad/s) samples, body FRD, at times t (see grid())."""
        t = self.grid(t)
        if len(t) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        gyro = self.v.body_rates(t)
        if self.filtered:
            k = np.round(t * self.fs).astype(np.int64)
            out = np.empty((len(k), 3))
            # In pieces of ~20 s of internal samples: memory stays bounded for long requests.
            step = int(20 * self.fs)
            start = 0
            while start < len(k):
                stop = int(np.searchsorted(k, k[start] + step, side="right"))
                self._generate_to(int(k[start]), int(k[stop - 1]) + 1)
                out[start:stop] = self.buf[k[start:stop] - self.buf_k0]
                start = stop
            return out, gyro
        prev = np.concatenate([[self.t_prev if self.t_prev is not None else np.nan], t[:-1]])
        span = t - prev
        if not np.isfinite(span[0]) or span[0] <= 0:
            span[0] = span[1] if len(t) > 1 and span[1] > 0 else 0.01
        span = np.where(span > 0, span, np.nan)
        self.t_prev = float(t[-1])
        f, _ = self.v.specific_force(t)
        noise = self.rng.standard_normal((len(t), 3)) * np.sqrt(self.s_v / span[:, None])
        noise = np.nan_to_num(noise)  # a repeated time carries no new noise interval
        return f + self.v.accel_bias(t) + noise, gyro


class GpsReceiver:
    """GPS fixes at the caller's times: delayed truth + white + Gauss-Markov errors."""

    def __init__(self, vehicle):
        self.v = vehicle
        c = vehicle.cfg
        e = c.effects
        self.white = vehicle.rng("gps_white")
        self.vel_gm = GaussMarkov(e.gps_vel_gm_sigma, e.gps_vel_gm_tau, vehicle.rng("gps_vel_gm"))
        self.pos_gm = GaussMarkov(e.gps_pos_gm_sigma, e.gps_pos_gm_tau, vehicle.rng("gps_pos_gm"))
        self.pos_real_std_m = math.hypot(c.pos_std, e.gps_pos_gm_sigma)
        self.vel_real_std_mps = math.hypot(c.vel_std, e.gps_vel_gm_sigma)

    def sample(self, t):
        """dict: pos_ned, vel_ned (measured), lat_deg, lon_deg, alt_m, h_acc_m, v_acc_m,
        vel_acc_mps (claimed), truth_time (t - latency)."""
        c = self.v.cfg
        e = c.effects
        t = np.asarray(t, float)
        tt = t - e.gps_latency_s
        pos, vel, _ = self.v.kinematics(tt)
        n = len(t)
        pos = pos + self.white.standard_normal((n, 3)) * c.pos_std
        vel = vel + self.white.standard_normal((n, 3)) * c.vel_std
        if e.gps_vel_gm_sigma > 0:
            vel = vel + self.vel_gm.at(t)
        if e.gps_pos_gm_sigma > 0:
            pos = pos + self.pos_gm.at(t)
        lat, lon, h = ned_to_geodetic(pos, c.origin) if n else (np.zeros(0),) * 3
        return {"pos_ned": pos, "vel_ned": vel, "lat_deg": lat, "lon_deg": lon, "alt_m": h,
                "h_acc_m": e.acc_claim_factor * self.pos_real_std_m,
                "v_acc_m": e.acc_claim_factor * self.pos_real_std_m,
                "vel_acc_mps": e.acc_claim_factor * self.vel_real_std_mps, "truth_time": tt}


class AttitudeReporter:
    """The attitude the autopilot reports: truth rotated by a slowly varying NED error."""

    def __init__(self, vehicle):
        self.v = vehicle
        e = vehicle.cfg.effects
        self.gm = GaussMarkov(math.radians(e.attitude_error_deg), e.attitude_error_tau_s,
                              vehicle.rng("attitude_error"))

    def sample(self, t):
        """Reported quaternions (N x 4) and body rates (N x 3, rad/s)."""
        t = np.asarray(t, float)
        q = self.v.attitude(t)
        if self.v.cfg.effects.attitude_error_deg > 0:
            q = quat_mul(rotvec_to_quat(self.gm.at(t)), q)
        return q, self.v.body_rates(t)


def ekf_dt_s(autopilot, params):
    """The EKF's prediction interval: ArduPilot EKF3 round(0.012 rate)/rate frames
    (AP_NavEKF3 _framesPerPrediction, at least 1); PX4 EKF2_PREDICT_US * 1e-6."""
    if autopilot == "px4":
        return float(params["EKF2_PREDICT_US"]) * 1e-6
    rate = float(params["SCHED_LOOP_RATE"])
    return max(1, round(0.012 * rate)) / rate


def implied_param(autopilot, s_v, params):
    """The accelerometer-noise parameter the truth implies: sqrt(max S_v / dt)."""
    dt = ekf_dt_s(autopilot, params)
    return {"name": "EKF2_ACC_NOISE" if autopilot == "px4" else "EK3_ACC_P_NSE",
            "value": math.sqrt(max(s_v) / dt), "dt_s": dt, "s_v_max_m2ps3": max(s_v)}
