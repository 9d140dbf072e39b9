//! [`Job`]: a [`JobSpec`] validated — every path absolute, every default filled, every
//! reference checked — and the stage plans the workers run.

use super::*;

/// A validated job: every path absolute, every default filled, every reference checked.
/// Built only by [`Job::from_spec`] (or its wrappers).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Job {
    /// The job's name.
    pub name: String,
    /// The spec as it was written (kept in the journal, so a restart rebuilds the same job).
    pub spec: JobSpec,
    /// The directory relative paths resolved against.
    pub base_dir: PathBuf,
    /// The run directory (absolute).
    pub run_dir: PathBuf,
    /// One plan per stage, in order; the coordinator fills in nothing but the group.
    pub stages: Vec<StagePlan>,
    /// The workers wanted.
    pub workers: u32,
    /// The fewest to continue with.
    pub min_workers: u32,
    /// Hosts allowed (empty: any).
    pub hosts: Vec<String>,
    /// The collective deadline (ms).
    pub collective_deadline_ms: u64,
    /// The hung-step timeout (ms).
    pub step_timeout_ms: u64,
    /// Re-forms allowed.
    pub max_restarts: u32,
    /// Evaluation, if asked for.
    pub evaluation: Option<EvaluationSpec>,
    /// The promotion gate, if any.
    pub promotion: Option<PromotionSpec>,
}

impl Job {
    /// Reads and validates the spec at `path`.
    pub fn load(path: &Path) -> Result<Job, SpecError> {
        let text = std::fs::read_to_string(path).map_err(|source| SpecError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let base = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        let base = absolute(&base);
        Job::from_toml(&text, path, &base)
    }

    /// Parses and validates spec text; `path` names it in errors, `base_dir` anchors its
    /// relative paths.
    pub fn from_toml(text: &str, path: &Path, base_dir: &Path) -> Result<Job, SpecError> {
        let spec = parse_spec(text, path)?;
        Job::from_spec(spec, path, base_dir)
    }

    /// Validates a parsed spec.
    pub fn from_spec(spec: JobSpec, path: &Path, base_dir: &Path) -> Result<Job, SpecError> {
        let bad = |key: String, message: String| SpecError::Invalid {
            path: path.to_path_buf(),
            key,
            message,
        };
        let base_dir = absolute(base_dir);
        if spec.zenoh.is_some() {
            return Err(bad(
                "zenoh".into(),
                "a job spec no longer carries zenoh settings: each process takes its own \
                 (--connect/--listen, --zenoh-config FILE; docs/security.md); remove the table"
                    .into(),
            ));
        }
        if spec.name.is_empty()
            || !spec
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        {
            return Err(bad(
                "name".into(),
                format!(
                    "{:?} must be non-empty letters, digits, '-', '_' or '.'",
                    spec.name
                ),
            ));
        }
        if !MODEL_CONFIGS.contains(&spec.model.config.as_str()) {
            return Err(bad(
                "model.config".into(),
                format!(
                    "unknown config {:?}; expected one of {MODEL_CONFIGS:?}",
                    spec.model.config
                ),
            ));
        }
        let mut overrides = BTreeMap::new();
        for (k, v) in &spec.model.overrides {
            let j = serde_json::to_value(v).map_err(|e| {
                bad(
                    format!("model.overrides.{k}"),
                    format!("not representable: {e}"),
                )
            })?;
            overrides.insert(k.clone(), j);
        }
        // A job with no NLL stage never teaches the policy its subtask text, so the policy is
        // built without it (`backbone.subtask_text`) unless the spec says otherwise.
        let any_text = spec
            .stages
            .iter()
            .enumerate()
            .any(|(i, st)| stage_loss_kind(st, i) != LossKind::Flow);
        let says_text = overrides.contains_key("backbone.subtask_text")
            || overrides
                .get("backbone")
                .is_some_and(|b| b.get("subtask_text").is_some());
        if !any_text && !says_text {
            overrides.insert(
                "backbone.subtask_text".to_string(),
                serde_json::Value::Bool(false),
            );
        }
        // The overrides must make a config the model takes: refused here, by path, not at run time.
        let merged: serde_json::Map<String, serde_json::Value> = overrides
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let cfg = joyra_model::config::ModelConfig::named(&spec.model.config)
            .and_then(|c| c.with_overrides(&merged))
            .map_err(|e| match e {
                joyra_model::error::ModelError::Override { key, reason } => {
                    bad(format!("model.overrides.{key}"), reason)
                }
                other => bad("model.overrides".into(), other.to_string()),
            })?;
        cfg.validate().map_err(|e| match e {
            joyra_model::error::ModelError::InvalidConfig { key, reason } => {
                bad(format!("model.overrides.{key}"), reason)
            }
            other => bad("model.overrides".into(), other.to_string()),
        })?;
        spec.policy
            .validate()
            .map_err(|why| bad("policy".into(), why))?;
        let init_from = spec.model.init_from.as_ref().map(|p| resolve(&base_dir, p));
        if init_from.is_some() && !spec.data.stats_from.is_empty() {
            return Err(bad(
                "data.stats_from".into(),
                "model.init_from takes the statistics of its checkpoint; stats_from would be ignored".into(),
            ));
        }
        if spec.model.refit_keyframes && init_from.is_none() {
            return Err(bad(
                "model.refit_keyframes".into(),
                "needs model.init_from: a fresh model fits its read-outs anyway".into(),
            ));
        }
        let model = ModelPlan {
            config: spec.model.config.clone(),
            overrides,
            init_from,
            // The keyframes' read-out's parameters (`joyra_model::readouts::pixel_ridge`).
            refit: if spec.model.refit_keyframes {
                vec!["expert.keyframe_ridge.".to_string()]
            } else {
                Vec::new()
            },
        };
        let run_dir = resolve(&base_dir, &spec.run_dir);
        let data_root = resolve(&base_dir, &spec.data.root);
        if spec.data.sources.is_empty() {
            return Err(bad("data.sources".into(), "no sources".into()));
        }
        let mut sources = Vec::new();
        for (i, s) in spec.data.sources.iter().enumerate() {
            if s.name.is_empty() {
                return Err(bad(format!("data.sources[{i}].name"), "empty".into()));
            }
            if joyra_sampler::episode::Source::from_name(&s.name).is_none() {
                return Err(bad(
                    format!("data.sources[{i}].name"),
                    format!(
                        "{:?} is not a data source; the sources are web, human, sim and real",
                        s.name
                    ),
                ));
            }
            if sources.iter().any(|p: &SourcePlan| p.name == s.name) {
                return Err(bad(
                    format!("data.sources[{i}].name"),
                    format!("source {:?} listed twice", s.name),
                ));
            }
            let dir = match &s.dir {
                Some(d) => resolve(&data_root, d),
                None => resolve(&data_root, Path::new(&s.name)),
            };
            sources.push(SourcePlan {
                name: s.name.clone(),
                dir,
                stats: true,
            });
        }
        for (i, name) in spec.data.stats_from.iter().enumerate() {
            if !sources.iter().any(|p| &p.name == name) {
                return Err(bad(
                    format!("data.stats_from[{i}]"),
                    format!("unknown source {name:?}; not in data.sources"),
                ));
            }
        }
        for (i, g) in spec.data.generate.iter().enumerate() {
            let Some(p) = sources.iter().find(|p| p.name == g.source) else {
                return Err(bad(
                    format!("data.generate[{i}].source"),
                    format!("unknown source {:?}; not in data.sources", g.source),
                ));
            };
            g.options(&p.dir)
                .map_err(|e| bad(format!("data.generate[{i}]"), e))?;
        }
        if !spec.data.stats_from.is_empty() {
            for p in &mut sources {
                p.stats = spec.data.stats_from.contains(&p.name);
            }
        }
        let w = &spec.workers;
        if w.count == 0 {
            return Err(bad("workers.count".into(), "must be at least 1".into()));
        }
        let min_workers = w.min_count.unwrap_or(w.count);
        if min_workers == 0 || min_workers > w.count {
            return Err(bad(
                "workers.min_count".into(),
                format!("{min_workers} must be in 1..={}", w.count),
            ));
        }
        if w.collective_deadline_ms == 0 || w.step_timeout_ms == 0 {
            return Err(bad(
                "workers".into(),
                "collective_deadline_ms and step_timeout_ms must be positive".into(),
            ));
        }
        let c = &spec.checkpoint;
        if c.every_steps == 0 {
            return Err(bad(
                "checkpoint.every_steps".into(),
                "must be at least 1".into(),
            ));
        }
        if c.keep_last == 0 {
            return Err(bad(
                "checkpoint.keep_last".into(),
                "must be at least 1 (resume needs the last checkpoint)".into(),
            ));
        }
        let checkpoint = CheckpointPlan {
            dir: match &c.dir {
                Some(d) => resolve(&base_dir, d),
                None => run_dir.join("checkpoints"),
            },
            every_steps: c.every_steps,
            keep_last: c.keep_last,
            keep_best: c.keep_best,
            best_metric: c.best_metric.clone(),
        };
        if spec.stages.is_empty() || spec.stages.len() > 3 {
            return Err(bad(
                "stages".into(),
                format!("{} stages; a job has 1 to 3", spec.stages.len()),
            ));
        }
        let mut stages = Vec::new();
        for (i, s) in spec.stages.iter().enumerate() {
            let key = |k: &str| format!("stages[{i}].{k}");
            let loss = stage_loss_kind(s, i);
            if s.steps == 0 {
                return Err(bad(key("steps"), "must be at least 1".into()));
            }
            let m = s.micro_batches;
            if m == 0 {
                return Err(bad(key("micro_batches"), "must be at least 1".into()));
            }
            if m < w.count {
                return Err(bad(
                    key("micro_batches"),
                    format!("{m} is fewer than workers.count = {}", w.count),
                ));
            }
            if !world_fits(m, w.count) {
                return Err(bad(
                    key("micro_batches"),
                    format!(
                        "{m} micro-batches cannot be split over workers.count = {} ranks: each \
                         rank takes an aligned block of M/W micro-batches, which must be a \
                         power of two for the fixed summation tree (M = W·2^k: {})",
                        w.count,
                        (0..4)
                            .map(|k| (w.count << k).to_string())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ));
            }
            if !world_fits(m, min_workers) {
                let can: Vec<String> = (1..=w.count)
                    .filter(|&n| spec.stages.iter().all(|t| world_fits(t.micro_batches, n)))
                    .map(|n| n.to_string())
                    .collect();
                return Err(bad(
                    "workers.min_count".into(),
                    format!(
                        "{min_workers}: a group re-formed with {min_workers} workers cannot split \
                         {}'s {m} micro-batches into power-of-two blocks; worker counts that can \
                         run every stage: {}",
                        key("micro_batches"),
                        can.join(", ")
                    ),
                ));
            }
            if s.global_batch == 0 || s.global_batch % m != 0 {
                return Err(bad(
                    key("global_batch"),
                    format!(
                        "{} is not a positive multiple of micro_batches = {m}",
                        s.global_batch
                    ),
                ));
            }
            let floor = s.lr.floor.unwrap_or(s.lr.peak / 10.0);
            if !(s.lr.peak.is_finite() && s.lr.peak > 0.0) {
                return Err(bad(key("lr.peak"), format!("{} must be > 0", s.lr.peak)));
            }
            if !(floor.is_finite() && (0.0..=s.lr.peak).contains(&floor)) {
                return Err(bad(
                    key("lr.floor"),
                    format!("{floor} must be in [0, peak = {}]", s.lr.peak),
                ));
            }
            if s.lr.warmup_steps > s.steps {
                return Err(bad(
                    key("lr.warmup_steps"),
                    format!("{} exceeds steps = {}", s.lr.warmup_steps, s.steps),
                ));
            }
            for (k, v) in [
                ("weight_decay", s.weight_decay),
                ("clip_grad_norm", s.clip_grad_norm),
                ("alpha", s.alpha),
            ] {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(bad(key(k), format!("{v} must be finite and ≥ 0")));
                }
            }
            if !(s.ema_decay.is_finite() && (0.0..1.0).contains(&s.ema_decay)) {
                return Err(bad(
                    key("ema_decay"),
                    format!("{} must be in [0, 1)", s.ema_decay),
                ));
            }
            if let Some(e) = &s.early_frames {
                if e.ticks == 0 {
                    return Err(bad(key("early_frames.ticks"), "must be at least 1".into()));
                }
                if !(e.fraction.is_finite() && (0.0..=1.0).contains(&e.fraction)) {
                    return Err(bad(
                        key("early_frames.fraction"),
                        format!("{} must be in [0, 1]", e.fraction),
                    ));
                }
            }
            if s.mixture.weights.is_empty() {
                return Err(bad(key("mixture.weights"), "no sources".into()));
            }
            let mut mixture = Vec::new();
            for (name, &weight) in &s.mixture.weights {
                if !sources.iter().any(|p| &p.name == name) {
                    return Err(bad(
                        key(&format!("mixture.weights.{name}")),
                        format!("unknown source {name:?}; not in data.sources"),
                    ));
                }
                if !(weight.is_finite() && weight >= 0.0) {
                    return Err(bad(
                        key(&format!("mixture.weights.{name}")),
                        format!("{weight} must be finite and ≥ 0"),
                    ));
                }
                let schedule = s.mixture.schedules.get(name).cloned().unwrap_or_default();
                for (j, &(step, wj)) in schedule.iter().enumerate() {
                    let kk = key(&format!("mixture.schedules.{name}[{j}]"));
                    if !(wj.is_finite() && wj >= 0.0) {
                        return Err(bad(kk, format!("weight {wj} must be finite and ≥ 0")));
                    }
                    // Steps count from 0, so the stage's last step is `steps − 1` (the
                    // sampler refuses a knot at `steps` when the stage starts; refuse it here,
                    // at submission, instead).
                    if step >= s.steps {
                        return Err(bad(
                            kk,
                            format!(
                                "step {step} is past the stage's last step {} (steps = {})",
                                s.steps.saturating_sub(1),
                                s.steps
                            ),
                        ));
                    }
                    if j > 0 && step <= schedule[j - 1].0 {
                        return Err(bad(kk, "steps must strictly increase".into()));
                    }
                }
                mixture.push(MixtureEntry {
                    source: name.clone(),
                    weight,
                    schedule,
                });
            }
            if let Some(name) = s
                .mixture
                .schedules
                .keys()
                .find(|n| !s.mixture.weights.contains_key(*n))
            {
                return Err(bad(
                    key(&format!("mixture.schedules.{name}")),
                    format!("source {name:?} has a schedule but no entry in mixture.weights"),
                ));
            }
            for step in [0, s.steps / 2, s.steps] {
                let total: f64 = mixture.iter().map(|e| e.weight_at(step)).sum();
                if total <= 0.0 {
                    return Err(bad(
                        key("mixture"),
                        format!("weights sum to 0 at step {step}"),
                    ));
                }
            }
            stages.push(StagePlan {
                stage: (i + 1) as u8,
                model: model.clone(),
                seed: spec.seed,
                sources: sources.clone(),
                mixture,
                steps: s.steps,
                global_batch: s.global_batch,
                micro_batches: m,
                lr: LrSchedule {
                    peak: s.lr.peak,
                    warmup_steps: s.lr.warmup_steps,
                    floor,
                },
                weight_decay: s.weight_decay,
                clip_grad_norm: s.clip_grad_norm,
                ema_decay: s.ema_decay,
                alpha: s.alpha,
                early_frames: s.early_frames,
                loss,
                checkpoint: checkpoint.clone(),
            });
        }
        if let Some(p) = &spec.promotion {
            for (k, v) in [
                ("promotion.min_success", p.min_success),
                ("promotion.beat_promoted_by", p.beat_promoted_by),
            ] {
                if !(0.0..=1.0).contains(&v) {
                    return Err(bad(k.into(), format!("{v} must be in [0, 1]")));
                }
            }
        }
        if let Some(e) = &spec.evaluation {
            if e.trials == 0 {
                return Err(bad("evaluation.trials".into(), "must be at least 1".into()));
            }
            if !matches!(e.setting.as_str(), "easy" | "hard") {
                return Err(bad(
                    "evaluation.setting".into(),
                    format!("{:?} is neither \"easy\" nor \"hard\"", e.setting),
                ));
            }
        }
        Ok(Job {
            name: spec.name.clone(),
            base_dir,
            run_dir,
            stages,
            workers: w.count,
            min_workers,
            hosts: w.hosts.clone(),
            collective_deadline_ms: w.collective_deadline_ms,
            step_timeout_ms: w.step_timeout_ms,
            max_restarts: w.max_restarts,
            evaluation: spec.evaluation.clone(),
            promotion: spec.promotion,
            spec,
        })
    }

    /// The total steps over every stage.
    pub fn total_steps(&self) -> u64 {
        self.stages.iter().map(|s| s.steps).sum()
    }
}

/// Parses spec text into the raw [`JobSpec`], naming the key path of any error.
pub fn parse_spec(text: &str, path: &Path) -> Result<JobSpec, SpecError> {
    let de = toml::Deserializer::new(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let key = e.path().to_string();
        SpecError::Parse {
            path: path.to_path_buf(),
            key,
            message: e.into_inner().to_string().trim_end().to_string(),
        }
    })
}

/// `p` made absolute (against the current directory) and cleaned lexically of `.` and `..`.
fn absolute(p: &Path) -> PathBuf {
    let joined = if p.is_absolute() {
        p.to_path_buf()
    } else {
        std::env::current_dir()
            .map(|d| d.join(p))
            .unwrap_or_else(|_| p.to_path_buf())
    };
    clean(&joined)
}

/// Removes `.` and resolves `..` lexically (no file-system access, no symlinks followed).
fn clean(p: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                if !out.pop() {
                    out.push("..");
                }
            }
            other => out.push(other.as_os_str()),
        }
    }
    out
}

/// `base.join(rel)`, cleaned.
fn resolve(base: &Path, rel: &Path) -> PathBuf {
    clean(&base.join(rel))
}

/// The loss of stage `i`: as written, or by position (`nll`, `nll_flow`, `flow`).
fn stage_loss_kind(s: &StageSpec, i: usize) -> LossKind {
    s.loss.unwrap_or(match i {
        0 => LossKind::Nll,
        1 => LossKind::NllFlow,
        _ => LossKind::Flow,
    })
}

/// Whether `world` ranks can run a stage of `micro` micro-batches with the bits of one rank:
/// one rank sums any `micro` with the whole tree; more need `micro = world · 2^k` (each rank's
/// aligned block is then a power-of-two subtree of the fixed tree).
pub fn world_fits(micro: u32, world: u32) -> bool {
    world == 1 || (world > 0 && micro.is_multiple_of(world) && (micro / world).is_power_of_two())
}
