//! Cost of one filter + covariance-matching step for the published two-axis case: the live path
//! runs it for every feedback epoch. Target: under 2 µs per step.

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use std::path::Path;

use vrwcal::config::Scenario;
use vrwcal::estimators::{Method, build};
use vrwcal::model::{Interval, Observation};
use vrwcal::sim::{SimSpec, simulate};

fn published_epochs() -> (
    vrwcal::config::Checked<2>,
    Vec<(Option<Interval<6, 2>>, Observation<6>)>,
) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/seed.toml");
    let cfg = Scenario::load(&path).unwrap().check::<2>(&path).unwrap();
    let spec = SimSpec {
        dt_s: 0.1,
        steps: 4000,
        s_v_m2s3: [1e-6, 1e-6],
        seed: 7,
        dt_jitter: 0.0,
    };
    let run = simulate::<6, 2>(&cfg, &spec);
    let epochs = run.data.epochs::<6>(&cfg).collect();
    (cfg, epochs)
}

fn step(c: &mut Criterion) {
    let (cfg, epochs) = published_epochs();
    for method in Method::ALL {
        // Warm the estimator up so the measured steps are steady-state ones.
        let mut est = build::<6, 2>(method, &cfg.setup());
        for (iv, obs) in &epochs[..2000] {
            est.step(iv.as_ref(), obs).unwrap();
        }
        let steady = &epochs[2000..];
        let mut i = 0;
        c.bench_function(&format!("{method}_step_2axis"), |b| {
            b.iter_batched_ref(
                || {
                    i = (i + 1) % steady.len();
                    &steady[i]
                },
                |(iv, obs)| est.step(black_box(iv.as_ref()), black_box(obs)).unwrap(),
                BatchSize::SmallInput,
            )
        });
    }
}

criterion_group!(benches, step);
criterion_main!(benches);
