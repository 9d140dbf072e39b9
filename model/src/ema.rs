//! [`Ema`]: an exponential moving average of the weights (Polyak averaging), the copy of the
//! parameters a flow-matching or diffusion policy is usually deployed with (Diffusion Policy,
//! Chi et al. 2023; openpi's `ema_decay`). Training goes on with the raw weights; after every
//! optimiser step the shadow copy moves a little towards them:
//!
//! ```text
//! d_n    = min(decay, (1 + n) / (10 + n))      n = updates so far
//! ema   += (1 − d_n) · (params − ema)
//! ```
//!
//! The warm-up `(1 + n) / (10 + n)` (TensorFlow's `ExponentialMovingAverage(num_updates)`)
//! keeps the first updates from anchoring the average to the random initialisation. Every
//! update is one sequential pass over the flat buffer in `f32`, so every rank of a
//! data-parallel group (same parameters, bit for bit) holds the same average.
//!
//! This type must not decide when to update or where its state is stored: the trainer calls
//! [`Ema::update`] after each step and checkpoints [`Ema::shadow`] and [`Ema::updates`].

use crate::error::ModelError;

/// The moving average of a flat parameter buffer (see the module docs).
#[derive(Debug, Clone)]
pub struct Ema {
    decay: f32,
    shadow: Vec<f32>,
    updates: u64,
}

impl Ema {
    /// An average with the given `decay` (in `[0, 1)`), starting at `params`.
    pub fn new(decay: f32, params: &[f32]) -> Result<Self, ModelError> {
        if !(decay.is_finite() && (0.0..1.0).contains(&decay)) {
            return Err(ModelError::BadHyperparameter {
                name: "ema_decay",
                reason: format!("{decay} must be in [0, 1)"),
            });
        }
        Ok(Ema {
            decay,
            shadow: params.to_vec(),
            updates: 0,
        })
    }

    /// The largest decay (the one reached once the warm-up is over).
    pub fn decay(&self) -> f32 {
        self.decay
    }

    /// The decay the next update uses: `min(decay, (1 + n) / (10 + n))`.
    pub fn next_decay(&self) -> f32 {
        let n = self.updates as f64;
        (self.decay as f64).min((1.0 + n) / (10.0 + n)) as f32
    }

    /// Moves the average towards `params` (same layout as at [`Ema::new`]).
    pub fn update(&mut self, params: &[f32]) -> Result<(), ModelError> {
        if params.len() != self.shadow.len() {
            return Err(ModelError::BufferLen {
                what: "EMA parameters",
                expected: self.shadow.len(),
                got: params.len(),
            });
        }
        let rate = 1.0 - self.next_decay();
        for (e, &p) in self.shadow.iter_mut().zip(params) {
            *e += rate * (p - *e);
        }
        self.updates += 1;
        Ok(())
    }

    /// The averaged weights (the layout of the parameters).
    pub fn shadow(&self) -> &[f32] {
        &self.shadow
    }

    /// How many updates the average has taken.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Restores the state a checkpoint saved.
    pub fn load_state(&mut self, shadow: &[f32], updates: u64) -> Result<(), ModelError> {
        if shadow.len() != self.shadow.len() {
            return Err(ModelError::BufferLen {
                what: "EMA weights",
                expected: self.shadow.len(),
                got: shadow.len(),
            });
        }
        self.shadow.copy_from_slice(shadow);
        self.updates = updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_average_follows_the_closed_form() {
        // Constant params p after start e0: e_n − p = (e0 − p) · Π (d_k).
        let mut ema = Ema::new(0.9, &[0.0, 10.0]).unwrap();
        let mut prod = 1.0f64;
        for _ in 0..100 {
            prod *= ema.next_decay() as f64;
            ema.update(&[1.0, 1.0]).unwrap();
        }
        assert_eq!(ema.updates(), 100);
        let want = [1.0 - prod, 1.0 + 9.0 * prod];
        for (got, want) in ema.shadow().iter().zip(want) {
            assert!((*got as f64 - want).abs() < 1e-5, "{got} vs {want}");
        }
        // The warm-up: first decay 0.1, then (1+n)/(10+n) until it reaches 0.9 (at n = 80).
        let fresh = Ema::new(0.9, &[0.0]).unwrap();
        assert!((fresh.next_decay() - 0.1).abs() < 1e-7);
        assert!((ema.next_decay() - 0.9).abs() < 1e-7);
    }

    #[test]
    fn bad_decay_and_lengths_are_refused() {
        for d in [1.0, -0.1, f32::NAN] {
            let e = Ema::new(d, &[0.0]).unwrap_err().to_string();
            assert!(e.contains("ema_decay"), "{e}");
        }
        let mut ema = Ema::new(0.5, &[0.0, 0.0]).unwrap();
        assert!(ema.update(&[1.0]).is_err());
        assert!(ema.load_state(&[1.0], 3).is_err());
        ema.load_state(&[2.0, 3.0], 7).unwrap();
        assert_eq!((ema.shadow(), ema.updates()), (&[2.0, 3.0][..], 7));
    }
}
