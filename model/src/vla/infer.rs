//! Inference as the paper runs it: [`Vla::infer`] generates the subtask text from the
//! KV-cached prefix, then integrates the flow from noise (τ = 0) to data (τ = 1).

use super::*;

impl Vla {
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

    /// Zeroes the flow's output in [`Vla::infer`] (on) or not (off, the default): the chunk
    /// is then 0 in the normalised action space plus the action prior, if any, so an
    /// evaluation measures what the parts around the learned flow do alone (fitted read-outs,
    /// the prior, the runtime's phase machine and gripper gate). Training is unaffected.
    pub fn set_flow_off(&mut self, off: bool) {
        self.flow_off = off;
    }

    /// Whether [`Vla::set_flow_off`] zeroes the flow's output.
    pub fn flow_off(&self) -> bool {
        self.flow_off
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
        let d = self.cfg.backbone.d_model;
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
        let vocab = self.cfg.backbone.vocab_size;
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
        if self.flow_off {
            a.fill(0.0);
        }
        let noise0 = a.clone();
        let mask = (example.action_mask.len() == chunk).then(|| example.action_mask.clone());
        let steps = self.cfg.flow.steps;
        // Without proprioception the expert's state token sees zeros.
        let blank_state;
        let expert_state: &[f32] = if self.cfg.expert.proprioception {
            &example.state
        } else {
            blank_state = vec![0.0; example.state.len()];
            &blank_state
        };
        let dtau = 1.0 / steps as f32;
        let mut v = vec![0.0; chunk];
        let mut keypose = None;
        // The context's projection does not depend on τ: once per chunk.
        let de = self.cfg.expert.d_model;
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
        // The fitted read-out's own prediction, reported whether or not the example carries
        // another next keypose to give the expert.
        let readout = self
            .readouts
            .pixel_ridge
            .as_ref()
            .map(|pr| pr.predict(&self.store, &[example.images.as_slice()]));
        // The add-ons' token (τ-independent too), from the image rows at the start of z.
        let kp_host = if !self.readouts.has_token() {
            None
        } else {
            self.tape.reset();
            let mut g = Graph {
                tape: &mut self.tape,
                store: &self.store,
            };
            let zn = g.input(nz, d, &z);
            let tok = self.readouts.token(
                &mut g,
                &TokenInputs {
                    pass: Pass::Infer,
                    hidden: zn,
                    image_rows: &[0],
                    examples: &[example],
                    indices: &[0],
                },
            );
            tok.map(|t| g.tape.value(g.store.flat(), t).to_vec())
        };
        // The flow's steps run off the tape (`crate::expert::ExpertInfer`): the context's
        // LayerNorm once per chunk, AdaLN's modulation in the cheaper exact form.
        self.expert_run.prepare(&self.expert, &ze_host, None);
        for k in 0..steps {
            // With the flow off every velocity is zeroed, so the chunk stays at 0: only the
            // last step runs, for the keypose head's reading of the expert's state row.
            if self.flow_off && k + 1 < steps {
                continue;
            }
            let tau = k as f32 * dtau;
            self.expert_run.velocity(
                self.tape.backend(),
                &self.expert,
                &self.store,
                expert_state,
                kp_host.as_deref(),
                &a,
                tau,
                &mut v,
            );
            if self.flow_off {
                v.fill(0.0);
            }
            // The keypose head's reading, once, at the last step.
            if k + 1 == steps {
                if let Some(head) = self.readouts.keypose.as_ref() {
                    let features = match self.cfg.readouts.keypose.source {
                        KeyposeSource::Expert => Some(self.expert_run.state_out()),
                        KeyposeSource::Keypoints => kp_host.as_deref(),
                    };
                    if let Some(f) = features {
                        self.tape.reset();
                        let mut g = Graph {
                            tape: &mut self.tape,
                            store: &self.store,
                        };
                        let fx = g.input(1, de, f);
                        let s = g.input(1, self.cfg.state_len(), expert_state);
                        let y = head.forward(&mut g, fx, s);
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
