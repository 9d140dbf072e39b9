//! Flow matching in the paper's convention (§Training Recipe): `a^τ = τ·a + (1 − τ)·ω`,
//! `ω ~ N(0, I)`, the expert predicts the flow `ω − a`; τ = 0 is noise, τ = 1 is data.
//! Since `da^τ/dτ = a − ω = −v`, inference starts from noise at τ = 0 and steps
//! `a ← a − v·Δτ` up to τ = 1 in a fixed number of Euler steps.
//!
//! τ law: `s ~ Beta(a, 1)` (a = 1.5 by default, the law openpi and GR00T use), `τ = τ_max·(1 − s)`.
//! openpi samples its time with Beta(1.5, 1), which favours *its* noise end (t = 1); our noise end
//! is τ = 0, so we flip it: the density of τ is ∝ (1 − τ/τ_max)^{a−1}, most weight near noise,
//! where the velocity is hardest to predict. Beta(a, 1) is sampled exactly by inversion,
//! `s = u^{1/a}`. All draws come from seeded ChaCha8 streams, one per example.

use crate::params::standard_normal;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The seeded stream of example `index` of a micro-batch drawn with `noise_seed`.
pub fn example_rng(noise_seed: u64, index: usize) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(noise_seed);
    r.set_stream(index as u64 + 1);
    r
}

/// Draw τ: `τ_max·(1 − u^{1/a})`.
pub fn sample_tau(rng: &mut ChaCha8Rng, beta_a: f32, tau_max: f32) -> f32 {
    let u: f64 = rng.gen::<f64>();
    let s = u.powf(1.0 / beta_a as f64);
    (tau_max as f64 * (1.0 - s)) as f32
}

/// Fill `out` with standard normal noise ω.
pub fn sample_noise(rng: &mut ChaCha8Rng, out: &mut [f32]) {
    for v in out {
        *v = standard_normal(rng);
    }
}

/// `a^τ = τ·a + (1 − τ)·ω` and the target `ω − a`, elementwise.
pub fn interpolate(
    tau: f32,
    actions: &[f32],
    noise: &[f32],
    noisy: &mut [f32],
    target: &mut [f32],
) {
    for (((x, t), &a), &w) in noisy
        .iter_mut()
        .zip(target.iter_mut())
        .zip(actions)
        .zip(noise)
    {
        *x = tau * a + (1.0 - tau) * w;
        *t = w - a;
    }
}

/// One Euler step toward the data: `a ← a − v·Δτ`.
pub fn euler_step(a: &mut [f32], v: &[f32], dtau: f32) {
    for (x, &vi) in a.iter_mut().zip(v) {
        *x -= vi * dtau;
    }
}
