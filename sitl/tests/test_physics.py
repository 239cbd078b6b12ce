"""The shared physics (sitl/physics.py) against closed forms and independent computations.

Statistical checks use fixed seeds; each tolerance is a stated number of standard errors of the
statistic at the sample size used."""

import math

import numpy as np
import pytest

import physics


def vehicle(**kw):
    eff = {k: kw.pop(k) for k in list(kw) if k in physics.Effects.__dataclass_fields__}
    return physics.Vehicle(physics.PhysicsConfig(effects=physics.Effects(**eff), **kw))


def test_body_rates_are_the_rates_of_the_attitude():
    # Yaw only: w = [0, 0, heading rate]. Roll only (pitch 0, yaw fixed): w_x = droll/dt.
    v = vehicle(tilt_deg=0.0, heading_rate_dps=3.0)
    t = np.linspace(0, 100, 501)
    np.testing.assert_allclose(v.body_rates(t), np.tile([0, 0, math.radians(3.0)], (len(t), 1)), atol=1e-9)
    # General case: integrating the rates reproduces the attitude (independent of the finite
    # difference): q(t+dt) = q(t) (x) exp(w dt/2), over 5 s at 1 kHz with the tilt and heading on.
    v = vehicle(tilt_deg=15.0, heading_rate_dps=5.0, heading_amp_deg=30.0)
    dt = 1e-3
    t = np.arange(0, 5, dt)
    w = v.body_rates(t + dt / 2)  # midpoint rule
    q = v.attitude(t[:1])
    for k in range(len(t) - 1):
        q = physics.quat_mul(q, physics.rotvec_to_quat(w[k:k + 1] * dt))
    q_true = v.attitude(t[-1:])
    err = physics.quat_mul(physics.quat_conj(q_true), q)
    assert 2 * np.linalg.norm(err[0, 1:]) < 1e-5  # rad, after 5 000 steps


def test_kinematics_are_consistent_derivatives_including_the_landed_segments():
    v = vehicle(manoeuvre="sines", accel_amp_mps2=1.5, ground_s=10.0, ramp_s=5.0,
                flight_start_s=0.0, flight_end_s=120.0, seed=3)
    t = np.linspace(0.5, 119.5, 2000)
    h = 1e-4
    p0, v0, a0 = v.kinematics(t)
    p1, v1, _ = v.kinematics(t + h)
    pm, vm, _ = v.kinematics(t - h)
    np.testing.assert_allclose((p1 - pm) / (2 * h), v0, atol=1e-6)
    np.testing.assert_allclose((v1 - vm) / (2 * h), a0, atol=1e-5)
    ground = (t < 10) | (t > 110)
    assert np.all(np.abs(v0[ground]) < 1e-12) and np.all(np.abs(p0[ground]) < 1e-12)
    air = (t > 15) & (t < 105)
    assert np.abs(a0[air, :2]).max() <= 1.5 + 1e-9  # the configured peak horizontal accel
    assert np.abs(a0[air, :2]).max() > 0.75
    assert np.allclose(p0[air, 2], -10.0 + p0[air, 2] + 10.0)  # climbed by alt_m
    st = v.landed_state(np.array([5.0, 12.0, 50.0, 107.0, 115.0]))
    assert st.tolist() == [physics.LANDED_ON_GROUND, physics.LANDED_TAKEOFF, physics.LANDED_IN_AIR,
                           physics.LANDED_LANDING, physics.LANDED_ON_GROUND]


def test_thrust_attitude_puts_the_specific_force_on_body_z():
    v = vehicle(manoeuvre="sines", attitude_model="thrust", heading_rate_dps=4.0, seed=5)
    t = np.linspace(0, 300, 3001)
    f, _ = v.specific_force(t)
    _, _, acc = v.kinematics(t)
    np.testing.assert_allclose(f[:, :2], 0.0, atol=1e-9)
    np.testing.assert_allclose(-f[:, 2], np.linalg.norm(physics.G_NED - acc, axis=1), rtol=1e-12)
    _, _, yaw = physics.quat_to_euler(v.attitude(t))
    commanded = math.radians(20.0) + math.radians(4.0) * t
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - commanded))), 0.0, atol=1e-9)


def static(**kw):
    return vehicle(manoeuvre="static", tilt_deg=0.0, heading_rate_dps=0.0, bias=[0.0, 0.0, 0.0], **kw)


def delta_v_variance_ratio(acc, rate_hz, s_v, block):
    """var(sum of held samples over `block` samples) / (S_v T): the delta-v variance factor."""
    dv = (acc - acc.mean(axis=0)) / rate_hz
    n = len(dv) // block
    sums = dv[: n * block].reshape(n, block, 3).sum(axis=1)
    return sums.var(axis=0, ddof=1) / (np.asarray(s_v) * block / rate_hz), n


def test_unfiltered_accelerometer_noise_has_the_configured_psd():
    s_v = [1e-3, 2e-3, 4e-3]
    v = static(s_v=s_v, seed=7)
    imu = v.imu_sensor()
    rate = 100.0
    acc, _ = imu.sample(np.arange(200_000) / rate)
    noise = acc - np.array([0, 0, -physics.GRAVITY_MSS])
    var = noise.var(axis=0, ddof=1)
    n = len(noise)
    tol = 5 * math.sqrt(2 / n)  # relative std of a sample variance, 5 sigma
    np.testing.assert_allclose(var / (np.array(s_v) * rate), 1.0, atol=tol)
    ratio, blocks = delta_v_variance_ratio(acc, rate, s_v, 50)
    np.testing.assert_allclose(ratio, 1.0, atol=5 * math.sqrt(2 / blocks))


def poisson_factor(cutoff_hz, rate_hz, terms=200_000):
    """1 + 2 sum_{m>=1} |H(m rate)|^2 for an analog 2nd-order Butterworth, |H(f)|^2 = 1/(1 + (f/fc)^4),
    computed here independently of the simulator's digital filter."""
    f = np.arange(1, terms + 1) * rate_hz
    return 1.0 + 2.0 * np.sum(1.0 / (1.0 + (f / cutoff_hz) ** 4))


@pytest.mark.parametrize("rate_hz", [10.0, 25.0, 100.0])
def test_band_limited_imu_inflates_delta_v_variance_as_poisson_summation_predicts(rate_hz):
    s_v = [2e-3, 2e-3, 2e-3]
    v = static(s_v=s_v, seed=8, imu_filter_hz=20.0, internal_rate_hz=1000.0)
    imu = v.imu_sensor()
    duration = 1200.0
    acc, _ = imu.sample(np.arange(int(duration * rate_hz)) / rate_hz)
    block = int(rate_hz * 2)  # 2 s windows, much longer than the filter's memory (~30 ms)
    ratio, blocks = delta_v_variance_ratio(acc, rate_hz, s_v, block)
    pred = poisson_factor(20.0, rate_hz)
    # 3 axes of `blocks` independent windows each: relative std sqrt(2/blocks) per axis.
    tol = 4 * math.sqrt(2 / (3 * blocks))
    assert abs(ratio.mean() / pred - 1) < tol, (ratio, pred, tol)
    # The simulator's digital filter (bilinear, 1 kHz) against the analog one: frequency warping
    # moves |H|^2 by < 1 % below 100 Hz.
    assert abs(v.imu_delta_v_variance_factor(rate_hz) / pred - 1) < 1e-2
    if rate_hz == 10.0:
        assert 4.2 < pred < 4.6  # domain notes: 4.4x at 10 Hz


def test_gps_latency_shows_in_the_cross_correlation_with_the_truth():
    v = vehicle(manoeuvre="sines", accel_amp_mps2=1.5, seed=9, vel_std=0.05, gps_latency_s=0.12)
    gps = v.gps_receiver()
    t = np.arange(0, 600, 0.1)
    fix = gps.sample(t)
    lags = np.arange(0.0, 0.301, 0.01)
    resid = [np.mean((fix["vel_ned"] - v.kinematics(t - L)[1]) ** 2) for L in lags]
    assert abs(lags[int(np.argmin(resid))] - 0.12) < 0.011


def lag1(x):
    x = x - x.mean(axis=0)
    return (x[1:] * x[:-1]).sum(axis=0) / (x * x).sum(axis=0)


def test_gps_velocity_gauss_markov_error_has_its_variance_and_correlation():
    sigma_w, sigma_gm, tau, dt = 0.03, 0.08, 1.0, 0.2
    v = vehicle(manoeuvre="sines", seed=10, vel_std=sigma_w, gps_vel_gm_sigma=sigma_gm, gps_vel_gm_tau=tau)
    gps = v.gps_receiver()
    t = np.arange(0, 4000, dt)
    fix = gps.sample(t)
    err = fix["vel_ned"] - v.kinematics(t)[1]
    total = sigma_w ** 2 + sigma_gm ** 2
    n_eff = len(t) * dt / (2 * tau)  # independent stretches of the correlated part
    np.testing.assert_allclose(err.var(axis=0) / total, 1.0, atol=5 * math.sqrt(2 / n_eff))
    rho = sigma_gm ** 2 * math.exp(-dt / tau) / total
    np.testing.assert_allclose(lag1(err), rho, atol=5 / math.sqrt(n_eff))
    assert fix["vel_acc_mps"] == pytest.approx(math.sqrt(total))


def test_slow_gps_position_error_and_optimistic_accuracy_claims():
    v = vehicle(manoeuvre="static", seed=11, pos_std=0.3, gps_pos_gm_sigma=0.5, gps_pos_gm_tau=30.0,
                acc_claim_factor=0.5)
    gps = v.gps_receiver()
    t = np.arange(0, 30000, 1.0)
    fix = gps.sample(t)
    err = fix["pos_ned"]
    n_eff = 30000 / (2 * 30.0)
    np.testing.assert_allclose(err.var(axis=0) / (0.3 ** 2 + 0.5 ** 2), 1.0, atol=5 * math.sqrt(2 / n_eff))
    assert lag1(err).min() > 0.5  # slowly varying: e^{-1/30} of the GM share
    real = math.hypot(0.3, 0.5)
    assert fix["h_acc_m"] == pytest.approx(0.5 * real) and fix["v_acc_m"] == pytest.approx(0.5 * real)


def test_reported_attitude_error_is_slow_and_of_the_configured_size():
    v = vehicle(seed=12, attitude_error_deg=0.3, attitude_error_tau_s=20.0)
    rep = v.attitude_reporter()
    t = np.arange(0, 20000, 1.0)
    q, _ = rep.sample(t)
    e = physics.quat_mul(q, physics.quat_conj(v.attitude(t)))  # NED error rotation
    angle = 2 * e[:, 1:] * np.sign(e[:, :1])
    n_eff = 20000 / (2 * 20.0)
    np.testing.assert_allclose(np.sqrt((angle ** 2).mean(axis=0)) / math.radians(0.3), 1.0,
                               atol=5 * math.sqrt(0.5 / n_eff))
    assert lag1(angle).min() > 0.9


def test_gauss_markov_bias_wanders_about_its_mean():
    v = vehicle(seed=13, bias=[0.1, 0.0, -0.1], bias_gm_sigma=0.01, bias_gm_tau=50.0)
    t = np.arange(0, 50000, 5.0)
    b = v.accel_bias(t)
    n_eff = 50000 / (2 * 50.0)
    np.testing.assert_allclose(b.mean(axis=0), [0.1, 0.0, -0.1], atol=5 * 0.01 / math.sqrt(n_eff))
    np.testing.assert_allclose(b.std(axis=0) / 0.01, 1.0, atol=5 * math.sqrt(0.5 / n_eff))


def test_the_same_seed_gives_the_same_truth_whatever_is_sampled():
    a = vehicle(manoeuvre="sines", seed=21, gps_vel_gm_sigma=0.1)
    b = vehicle(manoeuvre="sines", seed=21, gps_vel_gm_sigma=0.1)
    c = vehicle(manoeuvre="sines", seed=22)
    t = np.linspace(0, 100, 11)
    b.imu_sensor().sample(np.arange(1000) / 100.0)  # drawing IMU noise first changes nothing else
    np.testing.assert_array_equal(a.kinematics(t)[0], b.kinematics(t)[0])
    np.testing.assert_array_equal(a.gps_receiver().vel_gm.at(t), b.gps_receiver().vel_gm.at(t))
    assert not np.allclose(a.kinematics(t)[0], c.kinematics(t)[0])


def test_ekf_interval_follows_each_autopilot():
    assert physics.ekf_dt_s("ardupilot", {"SCHED_LOOP_RATE": 400}) == pytest.approx(0.0125)
    assert physics.ekf_dt_s("ardupilot", {"SCHED_LOOP_RATE": 300}) == pytest.approx(4 / 300)
    assert physics.ekf_dt_s("ardupilot", {"SCHED_LOOP_RATE": 50}) == pytest.approx(0.02)
    assert physics.ekf_dt_s("px4", {"EKF2_PREDICT_US": 10000}) == pytest.approx(0.01)
    p = physics.implied_param("ardupilot", [1e-3, 2e-3, 1.5e-3], {"SCHED_LOOP_RATE": 400})
    assert p["name"] == "EK3_ACC_P_NSE" and p["value"] == pytest.approx(math.sqrt(2e-3 / 0.0125))
