//! [`ParamStore`]: every parameter of the model in ONE flat, contiguous `Vec<f32>`, with named
//! views (name, shape, offset). The gradient buffer has exactly the same layout, so a collective
//! can reduce it in place and a checkpoint can write the parameters as named tensors.
//!
//! Names are stable and hierarchical (`backbone.layers.0.attn.wq`); the layout (order of views)
//! is the order of registration, which the model fixes at construction. This module does no I/O.

use crate::error::ModelError;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

/// Handle of one parameter tensor in a [`ParamStore`] (an index into its views).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamId(pub usize);

/// One named view into the flat buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamView {
    /// Stable hierarchical name, e.g. `backbone.layers.0.attn.wq`.
    pub name: String,
    /// Shape, row-major. Matrices are `[in, out]` for `x · W`.
    pub shape: Vec<usize>,
    /// First element in the flat buffer.
    pub offset: usize,
    /// Element count (product of `shape`).
    pub len: usize,
    /// Whether AdamW applies weight decay to it (matrices yes; norms, biases and embeddings
    /// of position no).
    pub decay: bool,
}

impl ParamView {
    /// The element range of this view in the flat buffer.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len
    }
}

/// How a parameter is initialised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// Every value zero.
    Zeros,
    /// Every value one (norm gains).
    Ones,
    /// Normal(0, std²), drawn from the store's seeded stream.
    Normal(f32),
}

/// All parameters in one flat buffer with named views. See the module doc.
#[derive(Debug, Clone)]
pub struct ParamStore {
    data: Vec<f32>,
    views: Vec<ParamView>,
    by_name: HashMap<String, usize>,
}

impl Default for ParamStore {
    fn default() -> Self {
        Self::new()
    }
}

impl ParamStore {
    /// An empty store.
    pub fn new() -> Self {
        ParamStore {
            data: Vec::new(),
            views: Vec::new(),
            by_name: HashMap::new(),
        }
    }

    /// Register a parameter, initialise it from `rng`, and return its handle. Registering the
    /// same name twice is a programming error of the model and panics.
    pub fn register(
        &mut self,
        name: &str,
        shape: &[usize],
        init: Init,
        decay: bool,
        rng: &mut ChaCha8Rng,
    ) -> ParamId {
        assert!(
            !self.by_name.contains_key(name),
            "parameter `{name}` registered twice (a model construction bug)"
        );
        let len: usize = shape.iter().product();
        let offset = self.data.len();
        match init {
            Init::Zeros => self.data.resize(offset + len, 0.0),
            Init::Ones => self.data.resize(offset + len, 1.0),
            Init::Normal(std) => {
                self.data.reserve(len);
                for _ in 0..len {
                    self.data.push(std * standard_normal(rng));
                }
            }
        }
        let id = self.views.len();
        self.views.push(ParamView {
            name: name.to_string(),
            shape: shape.to_vec(),
            offset,
            len,
            decay,
        });
        self.by_name.insert(name.to_string(), id);
        ParamId(id)
    }

    /// Total number of scalar parameters (the length of the flat buffer).
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether the store holds no parameter.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The flat buffer.
    pub fn flat(&self) -> &[f32] {
        &self.data
    }

    /// The flat buffer, mutable (the optimiser and collectives write here).
    pub fn flat_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// The views, in layout order.
    pub fn views(&self) -> &[ParamView] {
        &self.views
    }

    /// The view of a handle.
    pub fn view(&self, id: ParamId) -> &ParamView {
        &self.views[id.0]
    }

    /// The handle of a name.
    pub fn id(&self, name: &str) -> Result<ParamId, ModelError> {
        self.by_name
            .get(name)
            .map(|&i| ParamId(i))
            .ok_or_else(|| ModelError::UnknownParam {
                name: name.to_string(),
            })
    }

    /// The values of a handle.
    pub fn get(&self, id: ParamId) -> &[f32] {
        &self.data[self.views[id.0].range()]
    }

    /// The values of a name.
    pub fn get_named(&self, name: &str) -> Result<&[f32], ModelError> {
        let id = self.id(name)?;
        Ok(self.get(id))
    }

    /// Every parameter as (name, shape, values), in layout order (what a checkpoint writes).
    pub fn iter(&self) -> impl Iterator<Item = (&str, &[usize], &[f32])> {
        self.views
            .iter()
            .map(move |v| (v.name.as_str(), v.shape.as_slice(), &self.data[v.range()]))
    }

    /// Overwrite one named parameter; the length must match its shape.
    pub fn load_named(&mut self, name: &str, values: &[f32]) -> Result<(), ModelError> {
        let id = self.id(name)?;
        let v = &self.views[id.0];
        if values.len() != v.len {
            return Err(ModelError::ParamShape {
                name: name.to_string(),
                expected: v.shape.clone(),
                expected_len: v.len,
                got_len: values.len(),
            });
        }
        let r = v.range();
        self.data[r].copy_from_slice(values);
        Ok(())
    }

    /// Overwrite one named parameter, checking the shape as well as the length.
    pub fn load_named_shaped(
        &mut self,
        name: &str,
        shape: &[usize],
        values: &[f32],
    ) -> Result<(), ModelError> {
        let id = self.id(name)?;
        let v = &self.views[id.0];
        if v.shape != shape {
            return Err(ModelError::ParamShape {
                name: name.to_string(),
                expected: v.shape.clone(),
                expected_len: v.len,
                got_len: shape.iter().product(),
            });
        }
        self.load_named(name, values)
    }

    /// Overwrite the whole flat buffer (e.g. from a checkpoint in the same layout).
    pub fn load_flat(&mut self, values: &[f32]) -> Result<(), ModelError> {
        if values.len() != self.data.len() {
            return Err(ModelError::BufferLen {
                what: "parameter buffer",
                expected: self.data.len(),
                got: values.len(),
            });
        }
        self.data.copy_from_slice(values);
        Ok(())
    }

    /// A per-element weight-decay mask in the flat layout (1.0 decays, 0.0 does not).
    pub fn decay_mask(&self) -> Vec<f32> {
        let mut m = vec![0.0; self.data.len()];
        for v in &self.views {
            if v.decay {
                m[v.range()].iter_mut().for_each(|x| *x = 1.0);
            }
        }
        m
    }
}

/// One standard normal draw (Box–Muller on the seeded stream; deterministic across platforms).
pub fn standard_normal(rng: &mut ChaCha8Rng) -> f32 {
    loop {
        let u1: f64 = rng.gen::<f64>();
        let u2: f64 = rng.gen::<f64>();
        if u1 > 1e-300 {
            let r = (-2.0 * u1.ln()).sqrt();
            return (r * (2.0 * std::f64::consts::PI * u2).cos()) as f32;
        }
    }
}
