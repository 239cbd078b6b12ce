//! Cost of one `--method ml` epoch and one `--method mlx` epoch (the full real-feedback model:
//! 17 states, 13 parameters) for three axes (N = 9, six scalar feedback rows), and of the
//! Cramér–Rao bound for a long record. Issue 10's budget for the full model: ≤ 50 µs per epoch.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::SVector;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use vrwcal::crlb;
use vrwcal::estimators::ml::MaximumLikelihood;
use vrwcal::estimators::mlx::ExtendedMl;
use vrwcal::estimators::{Setup, VrwEstimator};
use vrwcal::model::{BiasModel, Interval, Observation};

/// A GPS-grade three-axis record: constant-ish models with a varying input, noisy feedback.
fn record(epochs: usize) -> Vec<(Interval<9, 3>, Observation<9>)> {
    let mut rng = StdRng::seed_from_u64(1);
    let noise = Normal::new(0.0, 1.0).expect("valid normal");
    let bias = [BiasModel {
        tau_s: 3600.0,
        sigma_ss_mps2: 0.01,
    }; 3];
    (0..epochs)
        .map(|k| {
            let dv = [0.01 * (k as f64 * 0.1).sin(), 0.0, -0.005];
            let iv = Interval::published(0.2, &dv, &bias);
            let pos: Vec<_> = (0..3).map(|_| Some((0.5 * noise.sample(&mut rng), 0.25))).collect();
            let vel: Vec<_> = (0..3).map(|_| Some((0.1 * noise.sample(&mut rng), 0.01))).collect();
            (iv, Observation::pos_vel(&pos, &vel))
        })
        .collect()
}

fn setup() -> Setup<9, 3> {
    let mut prior = SVector::<f64, 9>::zeros();
    for j in 0..3 {
        prior[3 * j] = 100.0;
        prior[3 * j + 1] = 10.0;
        prior[3 * j + 2] = 0.01;
    }
    Setup {
        initial_s_v_m2s3: [3e-3; 3],
        prior_std: prior,
    }
}

/// Settles `est` on a record, then measures its steady per-epoch cost.
fn bench_steps(c: &mut Criterion, name: &str, est: &mut dyn VrwEstimator<9, 3>) {
    let data = record(1024);
    est.step(None, &data[0].1).expect("first epoch");
    for (iv, obs) in &data[1..] {
        est.step(Some(iv), obs).expect("epoch");
    }
    let mut k = 0;
    c.bench_function(name, |b| {
        b.iter(|| {
            let (iv, obs) = &data[k % data.len()];
            k += 1;
            est.step(Some(black_box(iv)), black_box(obs)).expect("epoch");
        })
    });
}

fn mlx_step(c: &mut Criterion) {
    bench_steps(c, "mlx_step_3_axes", &mut ExtendedMl::new(&setup()));
}

/// A frozen `mlx` (θ fixed, no sensitivities): the 17-state filter and its likelihood alone.
fn mlx_frozen_step(c: &mut Criterion) {
    let mut est = ExtendedMl::new(&setup()).frozen_copy().expect("mlx has a frozen copy");
    bench_steps(c, "mlx_frozen_step_3_axes", est.as_mut());
}

fn ml_step(c: &mut Criterion) {
    let data = record(1024);
    let mut est = MaximumLikelihood::new(&setup());
    est.step(None, &data[0].1).expect("first epoch");
    // Settle the filter so the bench measures the steady per-epoch cost.
    for (iv, obs) in &data[1..] {
        est.step(Some(iv), obs).expect("epoch");
    }
    let mut k = 0;
    c.bench_function("ml_step_3_axes", |b| {
        b.iter(|| {
            let (iv, obs) = &data[k % data.len()];
            k += 1;
            est.step(Some(black_box(iv)), black_box(obs)).expect("epoch");
        })
    });
}

fn crlb_long_record(c: &mut Criterion) {
    let bias = [BiasModel::from_step_variance(3600.0, 5.55e-11, 0.1); 2];
    let iv = Interval::<6, 2>::published(0.1, &[0.0; 2], &bias);
    let obs = Observation::pos_vel(&[Some((0.0, 1e-8)); 2], &[Some((0.0, 1e-6)); 2]);
    let prior = SVector::<f64, 6>::from_column_slice(&[100.0, 10.0, 1e-3, 100.0, 10.0, 1e-3]);
    c.bench_function("crlb_published_50000_epochs", |b| {
        b.iter(|| crlb::fisher_information_constant(&iv, &obs, black_box(50_000), &[1e-6; 2], &prior).expect("bound"))
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = ml_step, mlx_step, mlx_frozen_step, crlb_long_record
}
criterion_main!(benches);
