//! [`Vla`]: the whole policy — VLM backbone + action expert over one [`ParamStore`] — with the
//! three calls the rest of joyra makes: [`Vla::loss_and_grad`] (one micro-batch of training),
//! [`Vla::loss`] (forward only, for evaluation) and [`Vla::infer`] (the paper's inference:
//! greedy subtask text from the KV-cached prefix, then the action chunk by Euler steps of the
//! flow from noise at τ = 0 to data at τ = 1, the prefix computed once).
//!
//! Packing: a micro-batch's sequences are stacked row-wise, each `[vision tokens (camera by
//! camera), prefix tokens, target tokens]`; attention runs per example under the prefix-LM
//! mask. Target token `j` is predicted from the row just before it (the last prefix row for
//! `j = 0`) and weighted by `target_mask[j]`. The expert's context z is the final-normed hidden
//! states of the vision + prefix rows and the first `expert_visible_targets` target rows (never
//! the FAST tokens after them); examples without actions take no flow loss. In stage 3 the
//! target rows beyond the expert-visible ones are not even fed. Noise and τ of example `i` come
//! from the seeded stream `(noise_seed, i)`, so a step is a pure function of
//! (parameters, examples, stage, noise_seed). Everything runs sequentially in a fixed order:
//! the same inputs give the same bits whatever the rayon thread count.
//!
//! It must not do I/O, own an optimiser or know about data sources.

use crate::action_space::ACTION_DIM;
use crate::backbone::{patchify, Backbone, BackboneInput, KvCache, SeqLayout};
use crate::backend::{Backend, CpuBackend, View, ViewMut};
use crate::batch::Example;
use crate::config::{KeyposeSource, ModelConfig};
use crate::error::ModelError;
use crate::expert::{Expert, ExpertInfer, ExpertRows};
use crate::flow;
use crate::kernels;
use crate::layers::{Builder, Graph};
use crate::loss::{LossReport, StageLoss};
use crate::params::ParamStore;
use crate::readouts::labels::{KeyframeReadout, Keyframes, Waypoints};
use crate::readouts::pixel_ridge::Target;
use crate::readouts::{LossInputs, Pass, Readouts, TokenInputs};
use crate::tape::{NodeId, Tape};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

mod check;
mod forward;
mod infer;

/// What [`Vla::infer`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Inference {
    /// The greedily generated subtask tokens (ending with `eos` unless cut by the limit).
    pub subtask_tokens: Vec<u32>,
    /// The action chunk, `horizon × ACTION_DIM`, row-major, normalised units.
    pub actions: Vec<f32>,
    /// What the keypose head (`ModelConfig::keypose_weight`) reads from this observation:
    /// each arm's next keypose (left xyz, right xyz) as the offset from the state in units
    /// of 10 cm, as `Example::keypose`. Read at the flow's last step (for a head on the
    /// expert's state row, on the chunk as it is then); `None` for a model without the head.
    /// A diagnostic: the actions never depend on it.
    pub keypose: Option<Vec<f32>>,
    /// What the fitted pixel read-out (`ModelConfig::pixel_ridge`) predicts for this
    /// observation, in the same units as `keypose`, whether or not the expert was given it
    /// (see [`Vla::infer`] on the keypose oracle); `None` for a model without the read-out.
    pub readout: Option<Vec<f32>>,
}

/// The policy. See the module doc.
#[derive(Debug)]
pub struct Vla {
    cfg: ModelConfig,
    store: ParamStore,
    backbone: Backbone,
    expert: Expert,
    readouts: Readouts,
    tape: Tape,
    input: BackboneInput,
    cache: KvCache,
    host: Vec<f32>,
    expert_run: ExpertInfer,
    noise_scale: f32,
    /// [`Vla::set_flow_off`].
    flow_off: bool,
}

/// Parameter count of a config (builds it once).
pub fn param_count(cfg: &ModelConfig) -> Result<usize, ModelError> {
    Ok(Vla::new(cfg.clone(), 0)?.param_count())
}

fn is_finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// The scalar value of loss term `node`, refused with the term's name when not finite.
fn term_value(g: &Graph<'_>, node: NodeId, what: &'static str) -> Result<f32, ModelError> {
    let value = g.tape.value(g.store.flat(), node)[0];
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ModelError::NonFinite { what, value })
    }
}

impl Vla {
    /// A freshly initialised policy; the same (config, seed) give the same parameters.
    pub fn new(cfg: ModelConfig, seed: u64) -> Result<Self, ModelError> {
        Self::with_backend(cfg, seed, Box::new(CpuBackend::default()))
    }

    /// The same on an explicit backend.
    pub fn with_backend(
        cfg: ModelConfig,
        seed: u64,
        backend: Box<dyn Backend>,
    ) -> Result<Self, ModelError> {
        cfg.validate()?;
        let mut store = ParamStore::new();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut bld = Builder {
            store: &mut store,
            rng: &mut rng,
            std: cfg.init_std,
        };
        let backbone = Backbone::new(&mut bld, &cfg);
        let expert = Expert::new(&mut bld, &cfg);
        let readouts = Readouts::new(&mut bld, &cfg);
        Ok(Vla {
            cfg,
            store,
            backbone,
            expert,
            readouts,
            tape: Tape::new(backend),
            input: BackboneInput::default(),
            cache: KvCache::default(),
            host: Vec::new(),
            expert_run: ExpertInfer::default(),
            noise_scale: 1.0,
            flow_off: false,
        })
    }

    /// The config.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The parameters.
    pub fn params(&self) -> &ParamStore {
        &self.store
    }

    /// Whether the config has a fixed pixel read-out (`ModelConfig::pixel_ridge`) that is not
    /// fitted yet: a fresh model's; a loaded checkpoint carries its fit.
    pub fn needs_pixel_ridge_fit(&self) -> bool {
        self.readouts
            .pixel_ridge
            .as_ref()
            .is_some_and(|r| !r.is_fitted(&self.store))
    }

    /// Fit the fixed pixel read-out on `frames` and write it into the parameters
    /// (`crate::readouts::pixel_ridge::fit`: `tasks`, each frame's task index, for routing by task;
    /// `progress` hearing a line per phase); `Ok(None)` for a config without one.
    pub fn fit_pixel_ridge(
        &mut self,
        frames: &[&Example],
        tasks: Option<&[usize]>,
        progress: &mut dyn FnMut(String),
    ) -> Result<Option<crate::readouts::pixel_ridge::RidgeFit>, ModelError> {
        let ridge = self.readouts.pixel_ridge.clone();
        self.fit_ridge(ridge, frames, tasks, progress)
    }

    /// Fit `ridge` (one of the expert's fitted read-outs, for its target) and load the fit.
    fn fit_ridge(
        &mut self,
        ridge: Option<crate::readouts::pixel_ridge::PixelRidge>,
        frames: &[&Example],
        tasks: Option<&[usize]>,
        progress: &mut dyn FnMut(String),
    ) -> Result<Option<crate::readouts::pixel_ridge::RidgeFit>, ModelError> {
        let Some(ridge) = ridge else {
            return Ok(None);
        };
        let fitted = crate::readouts::pixel_ridge::fit(
            frames,
            ridge.target,
            tasks,
            self.cfg.backbone.n_cameras,
            self.cfg.backbone.image_size,
            self.cfg.readouts.pixel_ridge.clusters,
            progress,
        )?;
        ridge.load(&mut self.store, &fitted)?;
        Ok(Some(fitted))
    }

    /// Whether the config has a keyframes' read-out (`ModelConfig::keyframe_ridge`) not yet
    /// fitted.
    pub fn needs_keyframe_fit(&self) -> bool {
        self.readouts
            .keyframe_ridge
            .as_ref()
            .is_some_and(|r| !r.is_fitted(&self.store))
    }

    /// Fit the keyframes' read-out on `frames` (episodes' first frames carrying
    /// `Example::keyframes`; `tasks` as for [`Vla::fit_pixel_ridge`]) and write it into the
    /// parameters; `Ok(None)` for a config without one.
    pub fn fit_keyframe_ridge(
        &mut self,
        frames: &[&Example],
        tasks: Option<&[usize]>,
        progress: &mut dyn FnMut(String),
    ) -> Result<Option<crate::readouts::pixel_ridge::RidgeFit>, ModelError> {
        let ridge = self.readouts.keyframe_ridge.clone();
        self.fit_ridge(ridge, frames, tasks, progress)
    }

    /// The keyframes' read-out of an episode's first frame (`images`, one per camera, as
    /// `Example::images`), typed by what it was fitted to (`readouts::labels`): each arm's
    /// grasp and release poses, or its waypoints, as offsets from the first frame's state;
    /// `None` for a config without one.
    pub fn keyframe_prediction(
        &self,
        images: &[Vec<f32>],
    ) -> Result<Option<KeyframeReadout>, ModelError> {
        let Some(r) = self.readouts.keyframe_ridge.as_ref() else {
            return Ok(None);
        };
        let v = r.predict(&self.store, &[images]);
        Ok(Some(match r.target {
            Target::Waypoints => KeyframeReadout::Waypoints(Waypoints::from_tensor(v)?),
            Target::KeyframePoses => KeyframeReadout::Keyframes(Keyframes::from_tensor(v, true)?),
            Target::Keyframes | Target::NextKeypose => {
                KeyframeReadout::Keyframes(Keyframes::from_tensor(v, false)?)
            }
        }))
    }

    /// The fixed pixel read-out's prediction for `example` (its next keypose, the units of
    /// `Example::keypose`); `None` for a config without one.
    pub fn pixel_ridge_prediction(&self, example: &Example) -> Option<Vec<f32>> {
        self.readouts
            .pixel_ridge
            .as_ref()
            .map(|r| r.predict(&self.store, &[example.images.as_slice()]))
    }

    /// The parameters, mutable (optimiser, checkpoint loading).
    pub fn params_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }

    /// Number of scalar parameters.
    pub fn param_count(&self) -> usize {
        self.store.len()
    }

    /// Floats held by the tape's reusable buffers (for memory reports).
    pub fn tape_capacity_floats(&self) -> usize {
        self.tape.capacity_floats()
    }
}
