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
use crate::batch::{Example, KEYPOSE_DIM};
use crate::config::{KeyposeSource, ModelConfig};
use crate::error::ModelError;
use crate::expert::{Expert, ExpertRows};
use crate::flow;
use crate::kernels;
use crate::layers::{Builder, Graph};
use crate::loss::{LossReport, StageLoss};
use crate::params::ParamStore;
use crate::tape::{NodeId, Tape};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Mixed into the flow's noise seed for the label noise of `ModelConfig::ridge_input_label_noise_m`.
const LABEL_NOISE_SALT: u64 = 0x6b65_7970_6f73_655f; // "keypose_"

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
    tape: Tape,
    input: BackboneInput,
    cache: KvCache,
    host: Vec<f32>,
    noise_scale: f32,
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
        Ok(Vla {
            cfg,
            store,
            backbone,
            expert,
            tape: Tape::new(backend),
            input: BackboneInput::default(),
            cache: KvCache::default(),
            host: Vec::new(),
            noise_scale: 1.0,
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
        self.expert
            .pixel_ridge
            .as_ref()
            .is_some_and(|r| !r.is_fitted(&self.store))
    }

    /// Fit the fixed pixel read-out on `frames` and write it into the parameters
    /// (`crate::pixel_ridge::fit`: `tasks`, each frame's task index, for routing by task;
    /// `progress` hearing a line per phase); `Ok(None)` for a config without one.
    pub fn fit_pixel_ridge(
        &mut self,
        frames: &[&Example],
        tasks: Option<&[usize]>,
        progress: &mut dyn FnMut(String),
    ) -> Result<Option<crate::pixel_ridge::RidgeFit>, ModelError> {
        let ridge = self.expert.pixel_ridge.clone();
        self.fit_ridge(ridge, frames, tasks, progress)
    }

    /// Fit `ridge` (one of the expert's fitted read-outs, for its target) and load the fit.
    fn fit_ridge(
        &mut self,
        ridge: Option<crate::pixel_ridge::PixelRidge>,
        frames: &[&Example],
        tasks: Option<&[usize]>,
        progress: &mut dyn FnMut(String),
    ) -> Result<Option<crate::pixel_ridge::RidgeFit>, ModelError> {
        let Some(ridge) = ridge else {
            return Ok(None);
        };
        let fitted = crate::pixel_ridge::fit(
            frames,
            ridge.target,
            tasks,
            self.cfg.n_cameras,
            self.cfg.image_size,
            self.cfg.pixel_ridge_clusters,
            progress,
        )?;
        ridge.load(&mut self.store, &fitted)?;
        Ok(Some(fitted))
    }

    /// Whether the config has a keyframes' read-out (`ModelConfig::keyframe_ridge`) not yet
    /// fitted.
    pub fn needs_keyframe_fit(&self) -> bool {
        self.expert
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
    ) -> Result<Option<crate::pixel_ridge::RidgeFit>, ModelError> {
        let ridge = self.expert.keyframe_ridge.clone();
        self.fit_ridge(ridge, frames, tasks, progress)
    }

    /// The keyframes' read-out of an episode's first frame (`images`, one per camera, as
    /// `Example::images`): `KEYFRAME_DIM` values, each arm's grasp and release poses in
    /// order as offsets from the first frame's state (units of 10 cm, layout `[arm][k][xyz]`);
    /// `None` for a config without one.
    pub fn keyframe_prediction(&self, images: &[Vec<f32>]) -> Option<Vec<f32>> {
        self.expert
            .keyframe_ridge
            .as_ref()
            .map(|r| r.predict(&self.store, &[images]))
    }

    /// The fixed pixel read-out's prediction for `example` (its next keypose, the units of
    /// `Example::keypose`); `None` for a config without one.
    pub fn pixel_ridge_prediction(&self, example: &Example) -> Option<Vec<f32>> {
        self.expert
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

    /// Check one example against the config.
    pub fn check_example(&self, index: usize, e: &Example) -> Result<(), ModelError> {
        let c = &self.cfg;
        let bad = |field, reason: String| {
            Err(ModelError::BadExample {
                index,
                field,
                reason,
            })
        };
        if e.images.len() != c.n_cameras {
            return bad(
                "images",
                format!(
                    "{} camera views, the config has {}",
                    e.images.len(),
                    c.n_cameras
                ),
            );
        }
        let img_len = 3 * c.image_size * c.image_size;
        for (k, im) in e.images.iter().enumerate() {
            if im.len() != img_len {
                return bad(
                    "images",
                    format!(
                        "view {k} has {} values, expected 3×{}×{} = {img_len}",
                        im.len(),
                        c.image_size,
                        c.image_size
                    ),
                );
            }
            if !is_finite(im) {
                return bad("images", format!("view {k} holds a non-finite value"));
            }
        }
        if e.prefix_tokens.len() > c.max_prefix_tokens {
            return bad(
                "prefix_tokens",
                format!(
                    "{} tokens, at most {}",
                    e.prefix_tokens.len(),
                    c.max_prefix_tokens
                ),
            );
        }
        if e.target_tokens.len() > c.max_target_tokens {
            return bad(
                "target_tokens",
                format!(
                    "{} tokens, at most {}",
                    e.target_tokens.len(),
                    c.max_target_tokens
                ),
            );
        }
        for (field, toks) in [
            ("prefix_tokens", &e.prefix_tokens),
            ("target_tokens", &e.target_tokens),
        ] {
            if let Some((j, t)) = toks
                .iter()
                .enumerate()
                .find(|(_, &t)| t as usize >= c.vocab_size)
            {
                return bad(
                    field,
                    format!(
                        "token {j} is id {t}, outside the vocabulary of {}",
                        c.vocab_size
                    ),
                );
            }
        }
        if e.target_mask.len() != e.target_tokens.len() {
            return bad(
                "target_mask",
                format!(
                    "{} weights for {} target tokens",
                    e.target_mask.len(),
                    e.target_tokens.len()
                ),
            );
        }
        if !is_finite(&e.target_mask) || e.target_mask.iter().any(|&w| w < 0.0) {
            return bad(
                "target_mask",
                "weights must be finite and non-negative".into(),
            );
        }
        if e.expert_visible_targets > e.target_tokens.len() {
            return bad(
                "expert_visible_targets",
                format!(
                    "{} of {} target tokens",
                    e.expert_visible_targets,
                    e.target_tokens.len()
                ),
            );
        }
        if e.state.len() != c.state_len() || !is_finite(&e.state) {
            return bad(
                "state",
                format!(
                    "{} values (must be {}: s_t and {} motions of {ACTION_DIM}, finite)",
                    e.state.len(),
                    c.state_len(),
                    c.state_history
                ),
            );
        }
        if !e.actions.is_empty() && e.actions.len() != c.chunk_len() {
            return bad(
                "actions",
                format!(
                    "{} values, expected 0 or {}×{ACTION_DIM} = {}",
                    e.actions.len(),
                    c.horizon,
                    c.chunk_len()
                ),
            );
        }
        if !is_finite(&e.actions) {
            return bad("actions", "a non-finite value".into());
        }
        if e.action_mask.len() != e.actions.len() {
            return bad(
                "action_mask",
                format!(
                    "{} values for {} actions",
                    e.action_mask.len(),
                    e.actions.len()
                ),
            );
        }
        if !is_finite(&e.action_mask) || e.action_mask.iter().any(|&m| m < 0.0) {
            return bad(
                "action_mask",
                "values must be finite and non-negative".into(),
            );
        }
        if !e.keypose.is_empty() && (e.keypose.len() != KEYPOSE_DIM || !is_finite(&e.keypose)) {
            return bad(
                "keypose",
                format!(
                    "{} values, expected 0 or {KEYPOSE_DIM}, finite",
                    e.keypose.len()
                ),
            );
        }
        if !e.action_prior.is_empty()
            && (e.action_prior.len() != c.chunk_len() || !is_finite(&e.action_prior))
        {
            return bad(
                "action_prior",
                format!(
                    "{} values, expected {} (horizon × {ACTION_DIM}), all finite",
                    e.action_prior.len(),
                    c.chunk_len()
                ),
            );
        }
        if c.keypose_prior_m_per_step.is_some()
            && e.action_prior.is_empty()
            && !e.actions.is_empty()
        {
            return bad(
                "action_prior",
                "the config has a keypose prior (keypose_prior_m_per_step) but the example \
                 carries none"
                    .into(),
            );
        }
        if e.keypose_mask.len() != e.keypose.len()
            || !is_finite(&e.keypose_mask)
            || e.keypose_mask.iter().any(|&m| m < 0.0)
        {
            return bad(
                "keypose_mask",
                format!(
                    "{} values for {} keypose values (finite, non-negative)",
                    e.keypose_mask.len(),
                    e.keypose.len()
                ),
            );
        }
        Ok(())
    }

    fn pack(&mut self, examples: &[Example], n_targets: impl Fn(&Example) -> usize) {
        let c = &self.cfg;
        let inp = &mut self.input;
        inp.patches.clear();
        inp.tokens.clear();
        inp.layout.clear();
        let mut off = 0;
        for e in examples {
            for im in &e.images {
                patchify(im, c.image_size, c.patch_size, &mut inp.patches);
            }
            let nt = n_targets(e);
            inp.tokens
                .extend(e.prefix_tokens.iter().map(|&t| t as usize));
            inp.tokens
                .extend(e.target_tokens[..nt].iter().map(|&t| t as usize));
            let l = SeqLayout {
                off,
                n_img: c.image_tokens(),
                n_prefix: e.prefix_tokens.len(),
                n_target: nt,
            };
            off += l.len();
            inp.layout.push(l);
        }
    }

    /// Record the forward pass of a micro-batch; returns the total-loss node (None when no
    /// term counted) and the report.
    fn forward(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
    ) -> Result<(Option<NodeId>, LossReport), ModelError> {
        if examples.is_empty() {
            return Err(ModelError::EmptyBatch);
        }
        for (i, e) in examples.iter().enumerate() {
            self.check_example(i, e)?;
        }
        if let StageLoss::Stage2 { alpha } = stage {
            if !(alpha.is_finite() && *alpha >= 0.0) {
                return Err(ModelError::InvalidConfig {
                    key: "alpha",
                    reason: format!("{alpha} must be finite and non-negative"),
                });
            }
        }
        let has_nll = stage.has_nll();
        self.pack(examples, |e| {
            if has_nll {
                e.target_tokens.len()
            } else {
                e.expert_visible_targets
            }
        });
        self.tape.reset();
        let patch_dim = self.cfg.patch_dim();
        let mut g = Graph {
            tape: &mut self.tape,
            store: &self.store,
        };
        let out = self.backbone.forward(&mut g, &self.input, patch_dim);
        let mut report = LossReport::default();
        let mut terms: Vec<(NodeId, f32)> = Vec::new();

        if has_nll {
            let (mut rows, mut targets, mut weights) = (Vec::new(), Vec::new(), Vec::new());
            for (e, l) in examples.iter().zip(&self.input.layout) {
                for (j, (&t, &w)) in e.target_tokens.iter().zip(&e.target_mask).enumerate() {
                    let row = l.prefix_len() + j;
                    if w > 0.0 && row > 0 {
                        rows.push(l.off + row - 1);
                        targets.push(t as usize);
                        weights.push(w);
                    }
                }
            }
            report.nll_tokens = weights.iter().sum();
            if report.nll_tokens > 0.0 {
                let logits = self.backbone.logits(&mut g, out.hidden, &rows);
                let nll = g.cross_entropy(logits, &targets, &weights);
                let v = term_value(&g, nll, "NLL")?;
                report.nll = Some(v);
                terms.push((nll, stage.nll_weight()));
            }
        }

        if stage.has_flow() {
            let flow_ex: Vec<usize> = (0..examples.len())
                .filter(|&i| {
                    !examples[i].actions.is_empty()
                        && examples[i].action_mask.iter().any(|&m| m > 0.0)
                })
                .collect();
            if !flow_ex.is_empty() {
                let h = self.cfg.horizon;
                let chunk = self.cfg.chunk_len();
                let draws = self.cfg.flow_samples;
                let mut z_rows = Vec::new();
                let nb = flow_ex.len() * draws;
                let mut erows = Vec::with_capacity(nb);
                let mut taus = Vec::with_capacity(nb);
                let (mut state, mut noisy, mut target, mut mask) = (
                    Vec::with_capacity(nb * self.cfg.state_len()),
                    vec![0.0; nb * chunk],
                    vec![0.0; nb * chunk],
                    Vec::with_capacity(nb * chunk),
                );
                let mut noise = vec![0.0; chunk];
                let mut masked_actions = Vec::with_capacity(chunk);
                let mut k = 0;
                for &i in &flow_ex {
                    let e = &examples[i];
                    let l = self.input.layout[i];
                    let zl = l.prefix_len() + e.expert_visible_targets;
                    // Masked elements (unrealised dimensions, padded steps) carry no data: their
                    // action is taken as 0, so whatever the example holds there changes nothing.
                    masked_actions.clear();
                    // With the keypose prior (`crate::action_prior`) the flow's data is the
                    // chunk less the prior.
                    masked_actions.extend(e.actions.iter().zip(&e.action_mask).enumerate().map(
                        |(j, (&a, &m))| {
                            if m > 0.0 {
                                a - e.action_prior.get(j).copied().unwrap_or(0.0)
                            } else {
                                0.0
                            }
                        },
                    ));
                    // Every draw of one example comes from its own stream, in order, so one
                    // draw gives exactly the single-draw loss.
                    let mut rng = flow::example_rng(noise_seed, i);
                    for _ in 0..draws {
                        erows.push(ExpertRows {
                            z_off: z_rows.len(),
                            z_len: zl,
                        });
                        // Each draw gets its own copy of the context rows (the expert modulates
                        // them by its τ); the gather's backward sums the copies' gradients.
                        z_rows.extend(l.off..l.off + zl);
                        let tau = flow::sample_tau(&mut rng, self.cfg.tau_beta_a, self.cfg.tau_max);
                        flow::sample_noise(&mut rng, &mut noise);
                        flow::interpolate(
                            tau,
                            &masked_actions,
                            &noise,
                            &mut noisy[k * chunk..(k + 1) * chunk],
                            &mut target[k * chunk..(k + 1) * chunk],
                        );
                        taus.push(tau);
                        // Without proprioception the expert's state token sees zeros.
                        if self.cfg.proprioception {
                            state.extend_from_slice(&e.state);
                        } else {
                            state.resize(state.len() + e.state.len(), 0.0);
                        }
                        mask.extend_from_slice(&e.action_mask);
                        k += 1;
                    }
                }
                report.flow_elements = mask.iter().sum();
                let z = g.gather_rows(out.hidden, &z_rows);
                let s = g.input(nb, self.cfg.state_len(), &state);
                let x = g.input(nb * h, ACTION_DIM, &noisy);
                // The keypoint tokens of each flow example (patch and pixel keypoints,
                // summed), one copy per draw.
                let patch_tok = self.expert.keypoints.as_ref().map(|kp| {
                    let image_rows: Vec<usize> =
                        flow_ex.iter().map(|&i| self.input.layout[i].off).collect();
                    kp.forward(&mut g, out.hidden, &image_rows)
                });
                // The flow examples' camera images, for the read-outs that see the pixels.
                let images: Vec<&[Vec<f32>]> = flow_ex
                    .iter()
                    .map(|&i| examples[i].images.as_slice())
                    .collect();
                let pixel_tok = self
                    .expert
                    .pixel_keypoints
                    .as_ref()
                    .map(|pk| pk.forward(&mut g, &images));
                let linear_tok = self
                    .expert
                    .pixel_linear
                    .as_ref()
                    .map(|pl| pl.forward(&mut g, &images));
                let ridge_tok = self.expert.pixel_ridge.as_ref().and_then(|pr| {
                    match self.cfg.ridge_input_label_noise_m {
                        None => pr.forward(&mut g, &images),
                        // The label, off by seeded noise: what the keyframes give at run time.
                        Some(sigma) => {
                            let sd = sigma / crate::batch::KEYPOSE_UNIT_M;
                            let mut given = Vec::with_capacity(flow_ex.len() * KEYPOSE_DIM);
                            for &i in &flow_ex {
                                let e = &examples[i];
                                let mut rng = flow::example_rng(noise_seed ^ LABEL_NOISE_SALT, i);
                                for j in 0..KEYPOSE_DIM {
                                    let l = e.keypose.get(j).copied().unwrap_or(0.0);
                                    given.push(l + sd * crate::params::standard_normal(&mut rng));
                                }
                            }
                            pr.project(&mut g, &given)
                        }
                    }
                });
                let tok = sum_tokens(&mut g, [patch_tok, pixel_tok, linear_tok, ridge_tok]);
                // The auxiliary keypose head's labels, one row per example (zeros and a zero
                // mask where an example has none); `None` when no example is labelled.
                let labels = self.expert.keypose.as_ref().and_then(|_| {
                    let n = flow_ex.len();
                    let (mut ky, mut km) =
                        (vec![0.0f32; n * KEYPOSE_DIM], vec![0.0f32; n * KEYPOSE_DIM]);
                    for (j, &i) in flow_ex.iter().enumerate() {
                        let e = &examples[i];
                        if e.keypose.len() == KEYPOSE_DIM && e.keypose_mask.len() == KEYPOSE_DIM {
                            ky[j * KEYPOSE_DIM..(j + 1) * KEYPOSE_DIM].copy_from_slice(&e.keypose);
                            km[j * KEYPOSE_DIM..(j + 1) * KEYPOSE_DIM]
                                .copy_from_slice(&e.keypose_mask);
                        }
                    }
                    km.iter().any(|&m| m > 0.0).then_some((ky, km))
                });
                // On the keypoint token: once per example, its first draw's state.
                if let (Some(head), Some(tok), Some((ky, km)), KeyposeSource::Keypoints) = (
                    self.expert.keypose.as_ref(),
                    tok,
                    labels.as_ref(),
                    self.cfg.keypose_source,
                ) {
                    let n = flow_ex.len();
                    let first_draws: Vec<usize> = (0..n).map(|j| j * draws).collect();
                    let sn = g.gather_rows(s, &first_draws);
                    let pred = head.forward(&mut g, tok, sn);
                    let yt = g.input(n, KEYPOSE_DIM, ky);
                    let ym = g.input(n, KEYPOSE_DIM, km);
                    let kl = g.masked_mse(pred, yt, ym);
                    report.keypose = Some(term_value(&g, kl, "keypose")?);
                    terms.push((kl, self.cfg.keypose_weight));
                }
                let extra = tok.map(|tok| {
                    let per_draw: Vec<usize> = (0..nb).map(|j| j / draws).collect();
                    g.gather_rows(tok, &per_draw)
                });
                let ze = self.expert.project_context(&mut g, z);
                let (v, state_out) = self.expert.forward(&mut g, ze, &erows, s, extra, x, &taus);
                // On the expert's state row: every draw, each with its example's label.
                if let (Some(head), Some((ky, km)), KeyposeSource::Expert) = (
                    self.expert.keypose.as_ref(),
                    labels.as_ref(),
                    self.cfg.keypose_source,
                ) {
                    let per_draw: Vec<usize> = (0..nb).map(|j| j / draws).collect();
                    let (mut yd, mut md) = (
                        Vec::with_capacity(nb * KEYPOSE_DIM),
                        Vec::with_capacity(nb * KEYPOSE_DIM),
                    );
                    for &j in &per_draw {
                        yd.extend_from_slice(&ky[j * KEYPOSE_DIM..(j + 1) * KEYPOSE_DIM]);
                        md.extend_from_slice(&km[j * KEYPOSE_DIM..(j + 1) * KEYPOSE_DIM]);
                    }
                    let pred = head.forward(&mut g, state_out, s);
                    let yt = g.input(nb, KEYPOSE_DIM, &yd);
                    let ym = g.input(nb, KEYPOSE_DIM, &md);
                    let kl = g.masked_mse(pred, yt, ym);
                    report.keypose = Some(term_value(&g, kl, "keypose")?);
                    terms.push((kl, self.cfg.keypose_weight));
                }
                let t = g.input(nb * h, ACTION_DIM, &target);
                let m = g.input(nb * h, ACTION_DIM, &mask);
                let fl = g.masked_mse(v, t, m);
                let fv = term_value(&g, fl, "flow")?;
                report.flow = Some(fv);
                terms.push((fl, 1.0));
            }
        }

        let mut total: Option<NodeId> = None;
        for (node, w) in terms {
            let scaled = if w == 1.0 {
                node
            } else {
                g.scale_shift(node, w, 0.0)
            };
            total = Some(match total {
                None => scaled,
                Some(t) => g.add(t, scaled),
            });
        }
        report.total = match total {
            Some(t) => g.tape.value(g.store.flat(), t)[0],
            None => 0.0,
        };
        Ok((total, report))
    }

    /// Loss of one micro-batch, forward only.
    pub fn loss(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
    ) -> Result<LossReport, ModelError> {
        Ok(self.forward(examples, stage, noise_seed)?.1)
    }

    /// Loss and gradient of ONE micro-batch. `grads` (the flat gradient buffer, the layout of
    /// [`Vla::params`]) is OVERWRITTEN with d loss / d params. Deterministic: the same
    /// (params, examples, stage, noise_seed) give the same bits.
    pub fn loss_and_grad(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
        grads: &mut [f32],
    ) -> Result<LossReport, ModelError> {
        self.loss_and_grad_with_hook(examples, stage, noise_seed, grads, &mut |_| {})
    }

    /// [`Vla::loss_and_grad`], calling `on_ready(range)` as soon as the gradient of each
    /// parameter (a contiguous range of `grads`) is final during backward, so a bucketed
    /// all-reduce can start before backward ends. Every parameter's range is reported exactly
    /// once; the ranges of parameters the stage does not use come first.
    pub fn loss_and_grad_with_hook(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
        grads: &mut [f32],
        on_ready: &mut dyn FnMut(std::ops::Range<usize>),
    ) -> Result<LossReport, ModelError> {
        self.loss_and_grad_with_values(examples, stage, noise_seed, grads, &mut |r, _| on_ready(r))
    }

    /// [`Vla::loss_and_grad_with_hook`], handing `on_ready` the range's final gradient values
    /// too (`&grads[range]`), so a bucketed all-reduce can copy a finished bucket out while
    /// backward still writes the rest of `grads`. Same ranges, same order, same bits.
    pub fn loss_and_grad_with_values(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
        grads: &mut [f32],
        on_ready: &mut dyn FnMut(std::ops::Range<usize>, &[f32]),
    ) -> Result<LossReport, ModelError> {
        if grads.len() != self.store.len() {
            return Err(ModelError::BufferLen {
                what: "gradient buffer",
                expected: self.store.len(),
                got: grads.len(),
            });
        }
        let (total, report) = self.forward(examples, stage, noise_seed)?;
        match total {
            Some(t) => self
                .tape
                .backward_with_values(&self.store, t, grads, on_ready),
            None => {
                grads.iter_mut().for_each(|g| *g = 0.0);
                for v in self.store.views() {
                    on_ready(v.range(), &grads[v.range()]);
                }
            }
        }
        Ok(report)
    }

    /// The scale of [`Vla::infer`]'s starting noise (1, the default, samples the learned
    /// distribution of chunks; 0 integrates the flow from the noise's mean, the chunk at the
    /// centre of that distribution, as diffusion and flow policies' "temperature" does).
    /// Training is unaffected. Refused unless finite and non-negative.
    pub fn set_noise_scale(&mut self, scale: f32) -> Result<(), ModelError> {
        if !scale.is_finite() || scale < 0.0 {
            return Err(ModelError::InvalidConfig {
                key: "noise_scale",
                reason: format!("{scale} (must be finite and >= 0)"),
            });
        }
        self.noise_scale = scale;
        Ok(())
    }

    /// The current starting-noise scale ([`Vla::set_noise_scale`]).
    pub fn noise_scale(&self) -> f32 {
        self.noise_scale
    }

    /// Inference as the paper runs it. The example's `target_tokens` are a forced start (the
    /// tokenizer's BOS, typically); then up to `max_subtask_tokens` tokens are generated
    /// greedily from the KV-cached prefix, stopping after `eos`. The expert then sees the
    /// prefix and every fed target token (start + generated, `eos` included — match this with
    /// `expert_visible_targets` in training) and integrates the flow in `flow_steps` Euler
    /// steps from noise (seeded by `noise_seed`) at τ = 0 to τ = 1; the prefix is computed once.
    /// When `example.action_mask` holds a full chunk (the embodiment's dimensions), masked
    /// elements follow the path of data 0, as in training, and come back as exactly 0.
    ///
    /// The keypose oracle, a diagnostic: an example that carries a keypose
    /// (`Example::keypose`, `KEYPOSE_DIM` values, which inference examples otherwise never
    /// do) gives it to the pixel read-out's projection in place of the fitted map's
    /// prediction, so an evaluation can ask what the policy does when told exactly where the
    /// task goes next (`deploy`'s `--keypose-oracle use`). Without the read-out it is ignored.
    pub fn infer(
        &mut self,
        example: &Example,
        max_subtask_tokens: usize,
        eos: u32,
        noise_seed: u64,
    ) -> Result<Inference, ModelError> {
        self.check_example(0, example)?;
        let d = self.cfg.d_model;
        self.pack(std::slice::from_ref(example), |e| e.target_tokens.len());
        self.tape.reset();
        let patch_dim = self.cfg.patch_dim();
        let out = {
            let mut g = Graph {
                tape: &mut self.tape,
                store: &self.store,
            };
            self.backbone.forward(&mut g, &self.input, patch_dim)
        };
        let params = self.store.flat();
        self.cache.fill(&self.tape, params, &out);
        let n = self.cache.len;
        // z: every row so far (vision, prefix, forced targets), then one per generated token.
        let mut z = std::mem::take(&mut self.host);
        z.clear();
        z.extend_from_slice(self.tape.value(params, out.hidden));
        let vocab = self.cfg.vocab_size;
        let mut logits = vec![0.0; vocab];
        let mut hidden = Vec::with_capacity(d);
        self.tape.backend().gemm(
            ViewMut::new(&mut logits, 1, vocab),
            View::new(&z[(n - 1) * d..n * d], 1, d),
            View::new(self.store.get(self.backbone.tok_emb), vocab, d).t(),
            1.0,
            false,
        );
        let mut generated = Vec::new();
        let mut pos = n;
        while generated.len() < max_subtask_tokens && pos < self.cfg.max_seq() {
            let t = kernels::argmax(&logits);
            generated.push(t as u32);
            self.backbone.decode_step(
                self.tape.backend(),
                &self.store,
                &mut self.cache,
                t,
                pos,
                &mut hidden,
                &mut logits,
            );
            z.extend_from_slice(&hidden);
            pos += 1;
            if t as u32 == eos {
                break;
            }
        }
        let nz = z.len() / d;
        // The flow: a ← a − v·Δτ from τ = 0 (noise) to τ = 1.
        let chunk = self.cfg.chunk_len();
        let mut a = vec![0.0; chunk];
        let mut rng = flow::example_rng(noise_seed, 0);
        flow::sample_noise(&mut rng, &mut a);
        if self.noise_scale != 1.0 {
            a.iter_mut().for_each(|x| *x *= self.noise_scale);
        }
        let noise0 = a.clone();
        let mask = (example.action_mask.len() == chunk).then(|| example.action_mask.clone());
        let steps = self.cfg.flow_steps;
        // Without proprioception the expert's state token sees zeros.
        let blank_state;
        let expert_state: &[f32] = if self.cfg.proprioception {
            &example.state
        } else {
            blank_state = vec![0.0; example.state.len()];
            &blank_state
        };
        let dtau = 1.0 / steps as f32;
        let mut v = vec![0.0; chunk];
        let mut keypose = None;
        // The context's projection does not depend on τ: once per chunk.
        let de = self.cfg.expert_d_model;
        self.tape.reset();
        let ze_host = {
            let mut g = Graph {
                tape: &mut self.tape,
                store: &self.store,
            };
            let zn = g.input(nz, d, &z);
            let ze = self.expert.project_context(&mut g, zn);
            g.tape.value(g.store.flat(), ze).to_vec()
        };
        // The keypoint token (τ-independent too), from the image rows at the start of z.
        // The pixel keypoints' token is added to it (both are summed in training too).
        let readouts = self.expert.keypoints.is_some()
            || self.expert.pixel_keypoints.is_some()
            || self.expert.pixel_linear.is_some()
            || self.expert.pixel_ridge.is_some();
        // The fitted read-out's own prediction, reported whether or not the oracle replaces it.
        let readout = self
            .expert
            .pixel_ridge
            .as_ref()
            .map(|pr| pr.predict(&self.store, &[example.images.as_slice()]));
        let kp_host = if !readouts {
            None
        } else {
            self.tape.reset();
            let mut g = Graph {
                tape: &mut self.tape,
                store: &self.store,
            };
            let patch_tok = self.expert.keypoints.as_ref().map(|kp| {
                let zn = g.input(nz, d, &z);
                kp.forward(&mut g, zn, &[0])
            });
            let pixel_tok = self
                .expert
                .pixel_keypoints
                .as_ref()
                .map(|pk| pk.forward(&mut g, &[example.images.as_slice()]));
            let linear_tok = self
                .expert
                .pixel_linear
                .as_ref()
                .map(|pl| pl.forward(&mut g, &[example.images.as_slice()]));
            let ridge_tok = self.expert.pixel_ridge.as_ref().and_then(|pr| {
                let pred = readout.as_deref().unwrap_or_default();
                if example.keypose.len() == KEYPOSE_DIM {
                    pr.project(&mut g, &example.keypose)
                } else {
                    pr.project(&mut g, pred)
                }
            });
            let tok = sum_tokens(&mut g, [patch_tok, pixel_tok, linear_tok, ridge_tok]);
            tok.map(|t| g.tape.value(g.store.flat(), t).to_vec())
        };
        for k in 0..steps {
            let tau = k as f32 * dtau;
            self.tape.reset();
            let mut g = Graph {
                tape: &mut self.tape,
                store: &self.store,
            };
            let zn = g.input(nz, de, &ze_host);
            let s = g.input(1, self.cfg.state_len(), expert_state);
            let x = g.input(self.cfg.horizon, ACTION_DIM, &a);
            let extra = kp_host.as_ref().map(|t| g.input(1, de, t));
            let (vn, state_out) = self.expert.forward(
                &mut g,
                zn,
                &[ExpertRows {
                    z_off: 0,
                    z_len: nz,
                }],
                s,
                extra,
                x,
                &[tau],
            );
            v.copy_from_slice(g.tape.value(g.store.flat(), vn));
            // The keypose head's reading, once, at the last step.
            if k + 1 == steps {
                if let Some(head) = self.expert.keypose.as_ref() {
                    let features = match self.cfg.keypose_source {
                        KeyposeSource::Expert => Some(state_out),
                        KeyposeSource::Keypoints => extra,
                    };
                    if let Some(f) = features {
                        let y = head.forward(&mut g, f, s);
                        keypose = Some(g.tape.value(g.store.flat(), y).to_vec());
                    }
                }
            }
            if let Some(m) = &mask {
                // Masked elements follow the path of data 0 exactly: v = ω there.
                for ((vi, &mi), &w) in v.iter_mut().zip(m.iter()).zip(&noise0) {
                    if mi <= 0.0 {
                        *vi = w;
                    }
                }
            }
            flow::euler_step(&mut a, &v, dtau);
        }
        self.host = z;
        // The keypose prior back on (training took it off the flow's data).
        if example.action_prior.len() == chunk {
            a.iter_mut()
                .zip(&example.action_prior)
                .for_each(|(x, &p)| *x += p);
        }
        if let Some(m) = &mask {
            for (x, &mi) in a.iter_mut().zip(m.iter()) {
                if mi <= 0.0 {
                    *x = 0.0;
                }
            }
        }
        if !is_finite(&a) {
            return Err(ModelError::NonFinite {
                what: "inferred action",
                value: a
                    .iter()
                    .copied()
                    .find(|x| !x.is_finite())
                    .unwrap_or(f32::NAN),
            });
        }
        Ok(Inference {
            subtask_tokens: generated,
            actions: a,
            keypose,
            readout,
        })
    }

    /// Hidden states (final-normed) of every row of one example's full forward, for tests of
    /// the KV cache against the packed path.
    pub fn hidden_states(&mut self, example: &Example) -> Result<Vec<f32>, ModelError> {
        self.check_example(0, example)?;
        self.pack(std::slice::from_ref(example), |e| e.target_tokens.len());
        self.tape.reset();
        let patch_dim = self.cfg.patch_dim();
        let mut g = Graph {
            tape: &mut self.tape,
            store: &self.store,
        };
        let out = self.backbone.forward(&mut g, &self.input, patch_dim);
        Ok(self.tape.value(self.store.flat(), out.hidden).to_vec())
    }
}

/// The sum of the read-out tokens a config has (patch keypoints, pixel keypoints, the linear
/// pixel read-out, the fitted one), in that order; `None` when it has none.
fn sum_tokens(g: &mut Graph<'_>, toks: [Option<NodeId>; 4]) -> Option<NodeId> {
    toks.into_iter().flatten().reduce(|a, b| g.add(a, b))
}
