//! Row-wise numeric kernels shared by the tape's ops and the KV-cached inference path:
//! normalisations, activations and a numerically stable softmax. Plain slices in, plain slices
//! out; sequential and in a fixed order, so every result is bit-deterministic. No allocation.

/// √(2/π), the GELU tanh-approximation constant.
const GELU_C: f32 = 0.797_884_6;
/// The cubic coefficient of the GELU tanh approximation.
const GELU_A: f32 = 0.044_715;

/// GELU (tanh approximation) of one value.
#[inline]
pub fn gelu(x: f32) -> f32 {
    let t = (GELU_C * (x + GELU_A * x * x * x)).tanh();
    0.5 * x * (1.0 + t)
}

/// d GELU(x) / dx.
#[inline]
pub fn gelu_grad(x: f32) -> f32 {
    let t = (GELU_C * (x + GELU_A * x * x * x)).tanh();
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * GELU_C * (1.0 + 3.0 * GELU_A * x * x)
}

/// The logistic sigmoid.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// SiLU (swish): x·σ(x).
#[inline]
pub fn silu(x: f32) -> f32 {
    x * sigmoid(x)
}

/// d SiLU(x) / dx.
#[inline]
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
        *v = (*v - m).exp();
        s += *v;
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
