//! Row-wise numeric kernels shared by the tape's ops and the KV-cached inference path:
//! normalisations, activations and a numerically stable softmax. Plain slices in, plain slices
//! out; sequential and in a fixed order, so every result is bit-deterministic. No allocation.
//! GELU's tanh, the sigmoid and softmax's exponentials are computed here (a branch-free e^x
//! for x ≤ 0) rather than by libm, so that the element loops over whole activations vectorise
//! (libm's `tanhf`/`expf` were a third of the instructions of an inference).

/// √(2/π), the GELU tanh-approximation constant.
const GELU_C: f32 = 0.797_884_6;
/// The cubic coefficient of the GELU tanh approximation.
const GELU_A: f32 = 0.044_715;

/// e^x for x ≤ 0 (the argument [`tanh`] needs), branch-free so that loops over slices
/// vectorise: x = n·ln2 + r with |r| ≤ ln2/2, e^r by a degree-6 Taylor polynomial (relative
/// error < 2·10⁻⁷ there), 2ⁿ put into the exponent bits. Inputs below −80 are clamped (the
/// result is then ~10⁻³⁵, far below anything the callers add it to).
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.max(-80.0);
    // Round to nearest by the 1.5·2²³ trick (no libm call, so the loop vectorises).
    const SHIFTER: f32 = 12_582_912.0;
    let n = (x * LOG2E + SHIFTER) - SHIFTER;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// tanh(u), branch-free and vectorisable: sign(u)·(1 − e)/(1 + e) with e = e^(−2|u|). Its
/// absolute error is below 3·10⁻⁷ everywhere (relative error grows only as u → 0, where the
/// callers add it to 1).
#[inline(always)]
pub fn tanh(u: f32) -> f32 {
    let e = exp_nonpositive(-2.0 * u.abs());
    ((1.0 - e) / (1.0 + e)).copysign(u)
}

/// GELU (tanh approximation) of one value.
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    let t = tanh(GELU_C * (x + GELU_A * x * x * x));
    0.5 * x * (1.0 + t)
}

/// d GELU(x) / dx.
#[inline(always)]
pub fn gelu_grad(x: f32) -> f32 {
    let t = tanh(GELU_C * (x + GELU_A * x * x * x));
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * GELU_C * (1.0 + 3.0 * GELU_A * x * x)
}

/// The logistic sigmoid, branch-free: with e = e^(−|x|), 1/(1 + e) for x ≥ 0 and e/(1 + e)
/// below (never overflows).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    let e = exp_nonpositive(-x.abs());
    let num = if x >= 0.0 { 1.0 } else { e };
    num / (1.0 + e)
}

/// SiLU (swish): x·σ(x).
#[inline(always)]
pub fn silu(x: f32) -> f32 {
    x * sigmoid(x)
}

/// d SiLU(x) / dx.
#[inline(always)]
pub fn silu_grad(x: f32) -> f32 {
    let s = sigmoid(x);
    s * (1.0 + x * (1.0 - s))
}

/// RMSNorm of one row: `y = x / rms(x) · g`; returns 1/rms.
#[inline]
pub fn rmsnorm_row(x: &[f32], g: &[f32], eps: f32, y: &mut [f32]) -> f32 {
    let mut ss = 0.0f32;
    for &v in x {
        ss += v * v;
    }
    let r = 1.0 / (ss / x.len() as f32 + eps).sqrt();
    for ((yo, &xv), &gv) in y.iter_mut().zip(x).zip(g) {
        *yo = xv * r * gv;
    }
    r
}

/// LayerNorm of one row without affine parameters: `y = (x − μ) / σ`; returns 1/σ.
#[inline]
pub fn layernorm_row(x: &[f32], eps: f32, y: &mut [f32]) -> f32 {
    let n = x.len() as f32;
    let mut s = 0.0f32;
    for &v in x {
        s += v;
    }
    let mu = s / n;
    let mut ss = 0.0f32;
    for &v in x {
        ss += (v - mu) * (v - mu);
    }
    let r = 1.0 / (ss / n + eps).sqrt();
    for (yo, &xv) in y.iter_mut().zip(x) {
        *yo = (xv - mu) * r;
    }
    r
}

/// In-place softmax of one row, entries from `valid` on set to exactly zero (masked).
#[inline]
pub fn softmax_row(row: &mut [f32], valid: usize) {
    let valid = valid.min(row.len());
    if valid == 0 {
        row.iter_mut().for_each(|v| *v = 0.0);
        return;
    }
    let mut m = f32::NEG_INFINITY;
    for &v in &row[..valid] {
        m = m.max(v);
    }
    let mut s = 0.0f32;
    for v in &mut row[..valid] {
        *v = exp_nonpositive(*v - m);
    }
    for &v in &row[..valid] {
        s += v;
    }
    let inv = 1.0 / s;
    for v in &mut row[..valid] {
        *v *= inv;
    }
    for v in &mut row[valid..] {
        *v = 0.0;
    }
}

/// log Σ exp of a row, stable.
#[inline]
pub fn logsumexp(row: &[f32]) -> f32 {
    let mut m = f32::NEG_INFINITY;
    for &v in row {
        m = m.max(v);
    }
    let mut s = 0.0f32;
    for &v in row {
        s += (v - m).exp();
    }
    m + s.ln()
}

/// Index of the largest entry (the first on ties).
pub fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in row.iter().enumerate() {
        if v > row[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_and_gelu_match_libm() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let u = i as f32 * 1e-4;
            let e = (tanh(u) as f64 - (u as f64).tanh()).abs();
            worst = worst.max(e);
            let g = 0.5
                * u as f64
                * (1.0 + (0.797_884_6 * (u as f64 + 0.044_715 * (u as f64).powi(3))).tanh());
            assert!(
                (gelu(u) as f64 - g).abs() <= 1e-6 * (1.0 + g.abs()),
                "gelu({u})"
            );
        }
        assert!(worst < 5e-7, "tanh worst absolute error {worst}");
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(tanh(1e4), 1.0);
        assert_eq!(tanh(-1e4), -1.0);
        assert!(tanh(-0.3) < 0.0 && tanh(0.3) > 0.0);
        for i in -100_000..=100_000 {
            let x = i as f32 * 1e-3;
            let want = 1.0 / (1.0 + (-(x as f64)).exp());
            assert!((sigmoid(x) as f64 - want).abs() <= 3e-7, "sigmoid({x})");
        }
        assert!(sigmoid(-200.0) < 1e-30);
        assert_eq!(sigmoid(200.0), 1.0);
        for i in 0..=8_000 {
            let x = -(i as f32) * 1e-2;
            let want = (x as f64).exp();
            let got = exp_nonpositive(x) as f64;
            assert!(
                (got - want).abs() <= 3e-7 * want + 1e-38,
                "exp({x}): {got} vs {want}"
            );
        }
    }
}
