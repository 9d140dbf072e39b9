//! The backend seam: the one trait ([`Backend`]) through which the tape runs its matrix
//! products, so that a GPU backend can go here later. [`CpuBackend`] runs every product through
//! faer into caller-owned buffers (no allocation). faer's own threading (`Par::rayon`) loses at
//! this model's small shapes (shared/notes/deps.md) and its blocking may depend on the thread
//! count, so it is used only above an opt-in threshold. Instead, a product of at least
//! [`SPLIT_MIN_MACS`] multiply-adds is cut into [`SPLIT_PARTS`] fixed pieces along its output
//! rows (a product of fewer rows from [`SPLIT_MIN_MACS_FEW`] on, and a single row from
//! [`SPLIT_MIN_MACS_ROW`] on: along its output columns, each piece reading half of the right
//! operand) — the cut depends on the shape alone, never on the thread count — and the pieces run under `rayon::join`: on a one-thread pool they run
//! one after the other, on two threads side by side, and every output element is the same
//! sequential faer reduction either way, so the bits do not depend on the thread count.
//!
//! A backend must be deterministic: the same inputs give the same bits on every call, whatever
//! the size of the rayon pool it runs in.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// A read-only row-major matrix view: `rows × cols` elements, rows `stride` apart, optionally
/// read transposed (then the logical shape is `cols × rows`).
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    /// Backing data; must hold `(rows − 1)·stride + cols` elements.
    pub data: &'a [f32],
    /// Stored rows.
    pub rows: usize,
    /// Stored columns.
    pub cols: usize,
    /// Distance between the starts of two stored rows.
    pub stride: usize,
    /// Use the transpose.
    pub trans: bool,
}

impl<'a> View<'a> {
    /// A dense row-major matrix.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        View {
            data,
            rows,
            cols,
            stride: cols,
            trans: false,
        }
    }
    /// A strided row-major matrix (e.g. one attention head's columns).
    pub fn strided(data: &'a [f32], rows: usize, cols: usize, stride: usize) -> Self {
        View {
            data,
            rows,
            cols,
            stride,
            trans: false,
        }
    }
    /// The same view, transposed.
    pub fn t(self) -> Self {
        View {
            trans: !self.trans,
            ..self
        }
    }
    /// Logical rows.
    pub fn nrows(&self) -> usize {
        if self.trans {
            self.cols
        } else {
            self.rows
        }
    }
    /// Logical columns.
    pub fn ncols(&self) -> usize {
        if self.trans {
            self.rows
        } else {
            self.cols
        }
    }
}

/// A mutable row-major output matrix.
#[derive(Debug)]
pub struct ViewMut<'a> {
    /// Backing data; must hold `(rows − 1)·stride + cols` elements.
    pub data: &'a mut [f32],
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Distance between the starts of two rows.
    pub stride: usize,
}

impl<'a> ViewMut<'a> {
    /// A dense row-major matrix.
    pub fn new(data: &'a mut [f32], rows: usize, cols: usize) -> Self {
        ViewMut {
            data,
            rows,
            cols,
            stride: cols,
        }
    }
    /// A strided row-major matrix.
    pub fn strided(data: &'a mut [f32], rows: usize, cols: usize, stride: usize) -> Self {
        ViewMut {
            data,
            rows,
            cols,
            stride,
        }
    }
}

/// Products with at least this many multiply-adds (`m·n·k`) are cut into [`SPLIT_PARTS`]
/// fixed pieces that may run in parallel (see the module doc). Below it a `rayon::join` costs
/// more than it saves.
pub const SPLIT_MIN_MACS: usize = 1 << 20;

/// A single-row product (a GEMV of KV-cached decoding, memory-bound) is cut along its output
/// columns from this many multiply-adds on: each piece then streams half of the weights.
pub const SPLIT_MIN_MACS_ROW: usize = 1 << 18;

/// A product of fewer than 64 rows (the expert's latents at inference, the LM head's target
/// rows) is cut along its output columns from this many multiply-adds on.
pub const SPLIT_MIN_MACS_FEW: usize = 1 << 19;

/// Pieces a large product is cut into (fixed: the cut must not depend on the thread count).
pub const SPLIT_PARTS: usize = 2;

/// Rows (or columns) a piece boundary is rounded to, so that each piece keeps whole
/// micro-kernel tiles.
const SPLIT_ALIGN: usize = 16;

/// Where the model's matrix products run. See the module doc.
pub trait Backend: Send + Sync + std::fmt::Debug {
    /// `c ← alpha·a·b` (or `c ← c + alpha·a·b` when `accumulate`). Shapes must agree:
    /// `a` is `m × k`, `b` is `k × n`, `c` is `m × n` (logical, after transposes).
    fn gemm(&self, c: ViewMut<'_>, a: View<'_>, b: View<'_>, alpha: f32, accumulate: bool);
    /// A short name for reports.
    fn name(&self) -> &'static str;
}

/// The faer CPU backend. See the module doc.
#[derive(Debug, Clone, Copy)]
pub struct CpuBackend {
    /// `m·n·k` above which faer's rayon parallelism is used; `usize::MAX` keeps everything
    /// sequential (the default: bit-identical results whatever the thread pool).
    pub par_threshold: usize,
    /// Threads for products above the threshold.
    pub threads: usize,
}

impl Default for CpuBackend {
    fn default() -> Self {
        CpuBackend {
            par_threshold: usize::MAX,
            threads: 1,
        }
    }
}

fn as_ref<'a>(v: View<'a>) -> MatRef<'a, f32> {
    let m = MatRef::from_row_major_slice_with_stride(v.data, v.rows, v.cols, v.stride);
    if v.trans {
        m.transpose()
    } else {
        m
    }
}

impl CpuBackend {
    /// One piece: faer, sequential (or faer-threaded above the opt-in threshold).
    fn piece(
        &self,
        c: MatMut<'_, f32>,
        a: MatRef<'_, f32>,
        b: MatRef<'_, f32>,
        alpha: f32,
        beta: Accum,
    ) {
        let (m, k, n) = (a.nrows(), a.ncols(), b.ncols());
        let par = if m.saturating_mul(n).saturating_mul(k) >= self.par_threshold && self.threads > 1
        {
            Par::rayon(self.threads)
        } else {
            Par::Seq
        };
        matmul(c, beta, a, b, alpha, par);
    }

    /// Cut a product into its fixed pieces (module doc) and run them under `rayon::join`:
    /// along the output rows when there are enough, else along the columns.
    fn split(
        &self,
        c: MatMut<'_, f32>,
        a: MatRef<'_, f32>,
        b: MatRef<'_, f32>,
        alpha: f32,
        beta: Accum,
    ) {
        let (m, k, n) = (a.nrows(), a.ncols(), b.ncols());
        let cut = |len: usize| (len / SPLIT_PARTS).div_ceil(SPLIT_ALIGN) * SPLIT_ALIGN;
        let macs = m.saturating_mul(n).saturating_mul(k);
        if m >= 4 * SPLIT_ALIGN && macs >= SPLIT_MIN_MACS {
            let r = cut(m);
            let (c0, c1) = c.split_at_row_mut(r);
            let (a0, a1) = a.split_at_row(r);
            rayon::join(
                || self.piece(c0, a0, b, alpha, beta),
                || self.piece(c1, a1, b, alpha, beta),
            );
        } else if n >= 4 * SPLIT_ALIGN
            && ((m == 1 && macs >= SPLIT_MIN_MACS_ROW) || macs >= SPLIT_MIN_MACS_FEW)
        {
            let q = cut(n);
            let (c0, c1) = c.split_at_col_mut(q);
            let (b0, b1) = b.split_at_col(q);
            rayon::join(
                || self.piece(c0, a, b0, alpha, beta),
                || self.piece(c1, a, b1, alpha, beta),
            );
        } else {
            self.piece(c, a, b, alpha, beta);
        }
    }
}

impl Backend for CpuBackend {
    fn gemm(&self, c: ViewMut<'_>, a: View<'_>, b: View<'_>, alpha: f32, accumulate: bool) {
        assert_eq!(
            a.ncols(),
            b.nrows(),
            "gemm: inner dimensions differ (a model construction bug)"
        );
        assert_eq!(
            (c.rows, c.cols),
            (a.nrows(), b.ncols()),
            "gemm: output shape differs (a model construction bug)"
        );
        let (m, k, n) = (a.nrows(), a.ncols(), b.ncols());
        if m == 0 || n == 0 {
            return;
        }
        // NOT `MatMut::from_row_major_slice_with_stride_mut`: in faer 0.24.4 it builds the view
        // with strides (1, row_stride), i.e. column-major, and the kernels then write out of
        // bounds (a segfault at 47×32·32×64). The column-major constructor + transpose is right.
        let mut cm =
            MatMut::from_column_major_slice_with_stride_mut(c.data, c.cols, c.rows, c.stride)
                .transpose_mut();
        if k == 0 {
            if !accumulate {
                for i in 0..m {
                    for j in 0..n {
                        cm[(i, j)] = 0.0;
                    }
                }
            }
            return;
        }
        let beta = if accumulate {
            Accum::Add
        } else {
            Accum::Replace
        };
        self.split(cm, as_ref(a), as_ref(b), alpha, beta);
    }

    fn name(&self) -> &'static str {
        "cpu-faer"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: View<'_>, b: View<'_>) -> Vec<f32> {
        let (m, k, n) = (a.nrows(), a.ncols(), b.ncols());
        let at = |i: usize, j: usize| {
            if a.trans {
                a.data[j * a.stride + i]
            } else {
                a.data[i * a.stride + j]
            }
        };
        let bt = |i: usize, j: usize| {
            if b.trans {
                b.data[j * b.stride + i]
            } else {
                b.data[i * b.stride + j]
            }
        };
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0f64;
                for p in 0..k {
                    s += at(i, p) as f64 * bt(p, j) as f64;
                }
                c[i * n + j] = s as f32;
            }
        }
        c
    }

    #[test]
    fn gemm_matches_naive_on_every_transpose_layout() {
        let be = CpuBackend::default();
        for &(m, k, n) in &[
            (47, 32, 64),
            (5, 3, 7),
            (64, 64, 64),
            (1, 32, 64),
            (150, 32, 32),
            (33, 1, 9),
        ] {
            for ta in [false, true] {
                for tb in [false, true] {
                    let a: Vec<f32> = (0..m * k)
                        .map(|i| ((i * 7 % 13) as f32 - 6.0) / 7.0)
                        .collect();
                    let b: Vec<f32> = (0..k * n)
                        .map(|i| ((i * 5 % 11) as f32 - 5.0) / 5.0)
                        .collect();
                    let av = if ta {
                        View::new(&a, k, m).t()
                    } else {
                        View::new(&a, m, k)
                    };
                    let bv = if tb {
                        View::new(&b, n, k).t()
                    } else {
                        View::new(&b, k, n)
                    };
                    let mut c = vec![0.0; m * n];
                    be.gemm(ViewMut::new(&mut c, m, n), av, bv, 1.0, false);
                    let want = naive(av, bv);
                    for (x, y) in c.iter().zip(&want) {
                        assert!(
                            (x - y).abs() < 1e-4,
                            "m={m} k={k} n={n} ta={ta} tb={tb}: {x} vs {y}"
                        );
                    }
                }
            }
        }
    }
}
