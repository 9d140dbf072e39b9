//! The job spec: a TOML file parsed in two stages, ripgrep-style — the raw [`JobSpec`] exactly
//! as written (serde, every table `deny_unknown_fields`, errors carrying the key path such as
//! `stages[1].mixture.wieght`), then [`Job`], validated and resolved (absolute paths, defaults
//! filled, every cross-reference checked), from which the coordinator builds the
//! [`joyra_wire::StagePlan`] each worker runs.
//!
//! This module must not open sessions or start anything; it reads one file and judges it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

mod generate;
mod job;

pub use generate::GenerateSpec;
pub use job::{parse_spec, world_fits, Job};

use joyra_deploy::runtime::policy::RunSettings;
use joyra_wire::{
    CheckpointPlan, EarlyFrames, LossKind, LrSchedule, MixtureEntry, ModelPlan, SourcePlan,
    StagePlan,
};
use serde::{Deserialize, Serialize};

fn is_default_run(r: &RunSettings) -> bool {
    *r == RunSettings::default()
}

/// The named model configs a job may ask for.
pub const MODEL_CONFIGS: [&str; 3] = ["tiny", "small", "base"];

/// An error reading or validating a job spec; every variant names the file and, where it
/// applies, the key.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SpecError {
    /// The file could not be read.
    #[error("cannot read job spec {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The TOML did not parse into a [`JobSpec`]: bad syntax, an unknown key, a wrong type.
    #[error("job spec {path}: at `{key}`: {message}")]
    Parse {
        /// The file (or `<submitted>` for text sent over the wire).
        path: PathBuf,
        /// The key path, e.g. `stages[1].mixture.wieght` (`.` for the top level).
        key: String,
        /// What the TOML parser said, with line and column.
        message: String,
    },
    /// The spec parsed but a value is not acceptable.
    #[error("job spec {path}: at `{key}`: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The key path of the offending value.
        key: String,
        /// Why it is refused.
        message: String,
    },
}

/// The raw job spec, exactly as the TOML file says it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    /// The job's name (a single zenoh key chunk: letters, digits, `-`, `_`, `.`).
    pub name: String,
    /// The seed fixing every global batch (with stage and step) and the model's init.
    #[serde(default)]
    pub seed: u64,
    /// The run directory: metrics, plots and (by default) checkpoints. Relative paths
    /// resolve against the spec file's directory.
    pub run_dir: PathBuf,
    /// The model.
    pub model: ModelSpec,
    /// The data.
    pub data: DataSpec,
    /// The stages, 1 to 3 of them, run in order.
    pub stages: Vec<StageSpec>,
    /// Checkpoint cadence and retention.
    #[serde(default)]
    pub checkpoint: CheckpointSpec,
    /// Evaluation after the last stage.
    #[serde(default)]
    pub evaluation: Option<EvaluationSpec>,
    /// The promotion gate.
    #[serde(default)]
    pub promotion: Option<PromotionSpec>,
    /// How the exported policy runs (`joyra_deploy::runtime::policy::RunSettings`): actions per
    /// re-plan, noise scale, gripper gate; written beside its weights at export.
    #[serde(default, skip_serializing_if = "is_default_run")]
    pub policy: RunSettings,
    /// The workers.
    #[serde(default)]
    pub workers: WorkersSpec,
    /// Refused when present: how a process reaches zenoh is its own (`--zenoh-config`, its
    /// flags), not a job's; the field only exists to say so by name.
    #[serde(default, skip_serializing)]
    pub zenoh: Option<toml::Value>,
}

/// `[model]`: a named config and overrides of its fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// `tiny`, `small` or `base`.
    pub config: String,
    /// Field overrides by path, e.g. `{ backbone.d_model = 96, expert = { layers = 2 } }`.
    #[serde(default)]
    pub overrides: BTreeMap<String, toml::Value>,
    /// Fine-tune: start the first stage from this checkpoint directory (relative to the job
    /// file) — its weights (the moving average where it has one), statistics and tokenizers
    /// — as openpi's weight loader and LeRobot's `--policy.path` do.
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    /// With `init_from`: fit the keyframes' read-out again before the first step instead of
    /// taking the checkpoint's (its labels changed, the flow's did not).
    #[serde(default)]
    pub refit_keyframes: bool,
}

/// `[data]`: where the sources live.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSpec {
    /// The data root; relative source directories resolve against it.
    pub root: PathBuf,
    /// The sources.
    pub sources: Vec<SourceSpec>,
    /// The sources whose episodes the normalisation statistics are taken from, for each
    /// embodiment they cover (e.g. `["sim"]`: a post-training run normalised by its target
    /// data, as openpi does); an embodiment they do not cover, and every embodiment when
    /// this is empty (the default), takes the statistics of all the sources.
    #[serde(default)]
    pub stats_from: Vec<String>,
    /// Data the job generates before its first stage (`[[data.generate]]`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub generate: Vec<GenerateSpec>,
}

/// `[[data.sources]]`: one source.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceSpec {
    /// Its name: `web`, `human`, `sim` or `real`.
    pub name: String,
    /// Its directory of MCAP files (default: `<root>/<name>`).
    #[serde(default)]
    pub dir: Option<PathBuf>,
}

/// `[[stages]]`: one stage of the recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSpec {
    /// The loss (default by position: `nll`, `nll_flow`, `flow`).
    #[serde(default)]
    pub loss: Option<LossKind>,
    /// The steps of the stage.
    pub steps: u64,
    /// Samples per global batch.
    pub global_batch: u32,
    /// Fixed micro-batches per global batch: `workers.count · 2^k`, dividing the batch.
    #[serde(default = "default_micro_batches")]
    pub micro_batches: u32,
    /// The mixture.
    pub mixture: MixtureSpec,
    /// The learning-rate schedule.
    pub lr: LrSpec,
    /// AdamW weight decay.
    #[serde(default = "default_weight_decay")]
    pub weight_decay: f64,
    /// Gradient-norm clip (0 = none).
    #[serde(default = "default_clip")]
    pub clip_grad_norm: f64,
    /// Decay of the moving average of the weights (EMA) that checkpoints carry and a policy
    /// export uses, in [0, 1) (0, the default: none; 0.999 is the usual choice).
    #[serde(default)]
    pub ema_decay: f64,
    /// α, the weight of the NLL term in stage 2's α·NLL + flow matching.
    #[serde(default = "default_alpha")]
    pub alpha: f64,
    /// Oversample each episode's first ticks: `{ ticks = 8, fraction = 0.5 }` reads half the
    /// samples at one of their episode's first 8 frames (`joyra_wire::EarlyFrames`). Default:
    /// none, every frame as likely as any other.
    #[serde(default)]
    pub early_frames: Option<EarlyFrames>,
}

fn default_micro_batches() -> u32 {
    1
}
fn default_weight_decay() -> f64 {
    0.01
}
fn default_clip() -> f64 {
    1.0
}
fn default_alpha() -> f64 {
    1.0
}

/// `[stages.mixture]`: source weights and optional piecewise-linear schedules.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixtureSpec {
    /// Weight per source name (normalised by the sampler; need not sum to 1).
    pub weights: BTreeMap<String, f64>,
    /// Optional `(step, weight)` knots per source, overriding its constant weight.
    #[serde(default)]
    pub schedules: BTreeMap<String, Vec<(u64, f64)>>,
}

/// `[stages.lr]`: linear warmup to `peak`, cosine down to `floor`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LrSpec {
    /// The peak learning rate.
    pub peak: f64,
    /// Warmup steps.
    #[serde(default)]
    pub warmup_steps: u64,
    /// The cosine floor (default peak/10).
    #[serde(default)]
    pub floor: Option<f64>,
}

/// `[checkpoint]`: cadence and retention.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointSpec {
    /// Where checkpoints go (default `<run_dir>/checkpoints`).
    #[serde(default)]
    pub dir: Option<PathBuf>,
    /// Commit every this many steps (and at each stage's end).
    #[serde(default = "default_every")]
    pub every_steps: u64,
    /// Keep the last K.
    #[serde(default = "default_keep_last")]
    pub keep_last: u32,
    /// Keep the best N by `best_metric`.
    #[serde(default = "default_keep_best")]
    pub keep_best: u32,
    /// The metric ranking "best" (lower is better).
    #[serde(default = "default_best_metric")]
    pub best_metric: String,
}

fn default_every() -> u64 {
    100
}
fn default_keep_last() -> u32 {
    3
}
fn default_keep_best() -> u32 {
    1
}
fn default_best_metric() -> String {
    "loss".to_string()
}

impl Default for CheckpointSpec {
    fn default() -> Self {
        CheckpointSpec {
            dir: None,
            every_steps: default_every(),
            keep_last: default_keep_last(),
            keep_best: default_keep_best(),
            best_metric: default_best_metric(),
        }
    }
}

/// `[evaluation]`: the benchmark run after the last stage.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluationSpec {
    /// The sim tasks to evaluate (empty: all six of the paper's benchmark).
    #[serde(default)]
    pub tasks: Vec<String>,
    /// Trials per task (the paper: 20).
    #[serde(default = "default_trials")]
    pub trials: u32,
    /// `easy` or `hard`.
    #[serde(default = "default_setting")]
    pub setting: String,
    /// The evaluation seed, counted from the split's first seed.
    #[serde(default)]
    pub seed: u64,
    /// The seed split: `val` (the default: a job's own evaluation gates its promotion, a
    /// development decision) or `test` (reported tables).
    #[serde(default = "default_split")]
    pub split: String,
}

fn default_split() -> String {
    "val".to_string()
}

fn default_trials() -> u32 {
    20
}
fn default_setting() -> String {
    "easy".to_string()
}

/// `[promotion]`: the gate a checkpoint must pass to become the robot's policy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PromotionSpec {
    /// The minimum mean success rate, 0–1.
    #[serde(default)]
    pub min_success: f64,
    /// It must beat the promoted policy's success rate by at least this much (0–1).
    #[serde(default)]
    pub beat_promoted_by: f64,
}

/// `[workers]`: the fleet the job needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkersSpec {
    /// Workers wanted.
    #[serde(default = "default_count")]
    pub count: u32,
    /// The fewest the job may continue with after losing some (default: `count`, so the
    /// job waits for a replacement).
    #[serde(default)]
    pub min_count: Option<u32>,
    /// Hosts the workers must run on (empty: any).
    #[serde(default)]
    pub hosts: Vec<String>,
    /// No collective waits longer than this (ms).
    #[serde(default = "default_deadline")]
    pub collective_deadline_ms: u64,
    /// A running group that reports no step for this long is declared hung and re-formed (ms).
    #[serde(default = "default_step_timeout")]
    pub step_timeout_ms: u64,
    /// How many times a job may re-form before it fails.
    #[serde(default = "default_restarts")]
    pub max_restarts: u32,
    /// Queue order: a higher priority is placed first; first submitted first within one.
    #[serde(default)]
    pub priority: i32,
    /// Fail the job if it has not started this long after its submission (ms; absent:
    /// wait as long as it takes).
    #[serde(default)]
    pub queue_timeout_ms: Option<u64>,
}

fn default_count() -> u32 {
    1
}
fn default_deadline() -> u64 {
    10_000
}
fn default_step_timeout() -> u64 {
    120_000
}
fn default_restarts() -> u32 {
    10
}

impl Default for WorkersSpec {
    fn default() -> Self {
        WorkersSpec {
            count: default_count(),
            min_count: None,
            hosts: Vec::new(),
            collective_deadline_ms: default_deadline(),
            step_timeout_ms: default_step_timeout(),
            max_restarts: default_restarts(),
            priority: 0,
            queue_timeout_ms: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "t"
run_dir = "runs/t"
[model]
config = "tiny"
[data]
root = "data"
sources = [{ name = "sim" }, { name = "real" }]
[[stages]]
steps = 10
global_batch = 4
micro_batches = 2
mixture = { weights = { sim = 1.0 } }
lr = { peak = 1e-3 }
[[stages]]
steps = 10
global_batch = 4
micro_batches = 2
lr = { peak = 1e-3, warmup_steps = 2 }
[stages.mixture]
weights = { sim = 0.5, real = 0.5 }
"#;

    fn job(text: &str) -> Result<Job, SpecError> {
        Job::from_toml(text, Path::new("job.toml"), Path::new("/base"))
    }

    #[test]
    fn good_spec_resolves_paths_and_defaults() {
        let j = job(GOOD).expect("valid spec");
        assert_eq!(j.stages.len(), 2);
        assert_eq!(j.stages[0].loss, LossKind::Nll);
        assert_eq!(j.stages[1].loss, LossKind::NllFlow);
        assert_eq!(j.run_dir, PathBuf::from("/base/runs/t"));
        assert_eq!(j.stages[0].sources[1].dir, PathBuf::from("/base/data/real"));
        assert_eq!(
            j.stages[0].checkpoint.dir,
            PathBuf::from("/base/runs/t/checkpoints")
        );
        assert!((j.stages[0].lr.floor - 1e-4).abs() < 1e-15);
        assert_eq!(j.total_steps(), 20);
        let up = job(&GOOD.replace("runs/t", "../runs/./t")).expect("valid");
        assert_eq!(up.run_dir, PathBuf::from("/runs/t"));
    }

    #[test]
    fn a_job_without_an_nll_stage_builds_its_policy_without_subtask_text() {
        // Whether stage `i`'s policy states its subtask, with the plan's overrides applied.
        let text_at = |j: &Job, i: usize| {
            let o: serde_json::Map<String, serde_json::Value> = j.stages[i]
                .model
                .overrides
                .iter()
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            joyra_model::config::ModelConfig::tiny()
                .with_overrides(&o)
                .expect("overrides apply")
                .backbone
                .subtask_text
        };
        let text = |j: &Job| text_at(j, 0);
        assert!(text(&job(GOOD).expect("valid")), "stage 1 teaches text");
        let flow_only = GOOD
            .replacen(
                "[[stages]]\nsteps = 10",
                "[[stages]]\nloss = \"flow\"\nsteps = 10",
                1,
            )
            .replacen(
                "[[stages]]\nsteps = 10",
                "[[stages]]\nloss = \"flow\"\nsteps = 10",
                1,
            );
        let j = job(&flow_only).expect("valid");
        assert_eq!(j.stages[1].loss, LossKind::Flow);
        for i in 0..j.stages.len() {
            assert!(!text_at(&j, i), "stage {i}");
        }
        // The spec's own word wins.
        let forced = flow_only.replace(
            "config = \"tiny\"",
            "config = \"tiny\"\noverrides = { backbone.subtask_text = true }",
        );
        assert!(text(&job(&forced).expect("valid")));
        // An override the model does not have is refused at validation, by its path.
        let unknown = GOOD.replace(
            "config = \"tiny\"",
            "config = \"tiny\"\noverrides = { expert.layerz = 2 }",
        );
        match job(&unknown) {
            Err(SpecError::Invalid { key, .. }) => assert_eq!(key, "model.overrides.expert.layerz"),
            other => panic!("wrong result {other:?}"),
        }
    }

    #[test]
    fn misspelt_key_is_named_with_its_path() {
        let bad = GOOD.replace("weights = { sim = 0.5", "wieght = { sim = 0.5");
        let e = job(&bad).expect_err("unknown key");
        match &e {
            SpecError::Parse { key, message, .. } => {
                assert_eq!(key, "stages[1].mixture.wieght", "{message}");
                assert!(message.contains("wieght"), "{message}");
            }
            other => panic!("wrong error {other:?}"),
        }
        assert!(e.to_string().contains("stages[1].mixture.wieght"));
    }

    #[test]
    fn wrong_type_is_named_with_its_path() {
        let bad = GOOD.replacen("steps = 10", "steps = \"ten\"", 1);
        match job(&bad) {
            Err(SpecError::Parse { key, .. }) => assert_eq!(key, "stages[0].steps"),
            other => panic!("wrong result {other:?}"),
        }
    }

    #[test]
    fn ema_decay_is_planned_and_checked() {
        let j = job(GOOD).expect("valid");
        assert_eq!(j.stages[0].ema_decay, 0.0, "off by default");
        let on = GOOD.replacen("steps = 10\n", "steps = 10\nema_decay = 0.999\n", 1);
        assert_eq!(job(&on).expect("valid").stages[0].ema_decay, 0.999);
        for v in ["1.0", "-0.5", "nan"] {
            let bad = GOOD.replacen("steps = 10\n", &format!("steps = 10\nema_decay = {v}\n"), 1);
            match job(&bad) {
                Err(SpecError::Invalid { key, message, .. }) => {
                    assert_eq!(key, "stages[0].ema_decay");
                    assert!(message.contains("[0, 1)"), "{message}");
                }
                other => panic!("ema_decay = {v}: wrong result {other:?}"),
            }
        }
    }

    #[test]
    fn early_frames_are_planned_and_checked() {
        assert_eq!(job(GOOD).expect("valid").stages[0].early_frames, None);
        let on = GOOD.replacen(
            "steps = 10\n",
            "steps = 10\nearly_frames = { ticks = 8, fraction = 0.5 }\n",
            1,
        );
        let e = job(&on).expect("valid").stages[0].early_frames;
        assert_eq!(
            e,
            Some(EarlyFrames {
                ticks: 8,
                fraction: 0.5
            })
        );
        for (v, k, why) in [
            ("ticks = 0, fraction = 0.5", "ticks", "at least 1"),
            ("ticks = 8, fraction = 1.5", "fraction", "[0, 1]"),
            ("ticks = 8, fraction = nan", "fraction", "[0, 1]"),
        ] {
            let bad = GOOD.replacen(
                "steps = 10\n",
                &format!("steps = 10\nearly_frames = {{ {v} }}\n"),
                1,
            );
            match job(&bad) {
                Err(SpecError::Invalid { key, message, .. }) => {
                    assert_eq!(key, format!("stages[0].early_frames.{k}"));
                    assert!(message.contains(why), "{message}");
                }
                other => panic!("early_frames {v}: wrong result {other:?}"),
            }
        }
        let misspelt = GOOD.replacen(
            "steps = 10\n",
            "steps = 10\nearly_frames = { tick = 8, fraction = 0.5 }\n",
            1,
        );
        assert!(matches!(job(&misspelt), Err(SpecError::Parse { .. })));
    }

    #[test]
    fn unknown_source_in_mixture_is_refused() {
        let bad = GOOD.replace("weights = { sim = 1.0 }", "weights = { simm = 1.0 }");
        match job(&bad) {
            Err(SpecError::Invalid { key, message, .. }) => {
                assert_eq!(key, "stages[0].mixture.weights.simm");
                assert!(message.contains("unknown source"));
            }
            other => panic!("wrong result {other:?}"),
        }
    }

    #[test]
    fn any_worker_count_runs_when_each_rank_takes_a_power_of_two_block() {
        let with = |count: u32, min: u32, micro: u32| {
            format!("{GOOD}\n[workers]\ncount = {count}\nmin_count = {min}\n")
                .replace("global_batch = 4", &format!("global_batch = {}", micro * 2))
                .replace("micro_batches = 2", &format!("micro_batches = {micro}"))
        };
        for (count, micro) in [(3, 3), (3, 12), (5, 10), (6, 6), (6, 24)] {
            let j = job(&with(count, 1, micro)).expect("M = W·2^k is valid");
            assert_eq!(j.workers, count);
        }
        // M not W·2^k: refused naming the stage's micro_batches.
        for (count, micro) in [(3, 4), (3, 9), (5, 15), (6, 18), (4, 6)] {
            match job(&with(count, 1, micro)) {
                Err(SpecError::Invalid { key, message, .. }) => {
                    assert_eq!(key, "stages[0].micro_batches", "W={count} M={micro}");
                    assert!(message.contains("power of two"), "{message}");
                }
                other => panic!("W={count} M={micro}: wrong result {other:?}"),
            }
        }
        // A re-form the fixed tree cannot run: refused naming min_count.
        match job(&with(6, 4, 12)) {
            Err(SpecError::Invalid { key, message, .. }) => {
                assert_eq!(key, "workers.min_count");
                assert!(message.contains("1, 3, 6"), "{message}");
            }
            other => panic!("wrong result {other:?}"),
        }
        assert!(job(&with(6, 3, 12)).is_ok());
        assert!(world_fits(12, 3) && world_fits(12, 6) && !world_fits(12, 4));
        assert!(!world_fits(12, 5) && world_fits(5, 5) && !world_fits(5, 0));
        assert!(world_fits(12, 1) && world_fits(6, 1), "one rank sums any M");
    }

    #[test]
    fn micro_batches_must_cover_workers_and_divide_batch() {
        let bad = format!("{GOOD}\n[workers]\ncount = 4\n");
        match job(&bad) {
            Err(SpecError::Invalid { key, .. }) => assert_eq!(key, "stages[0].micro_batches"),
            other => panic!("wrong result {other:?}"),
        }
        let bad = GOOD.replacen("global_batch = 4", "global_batch = 3", 1);
        match job(&bad) {
            Err(SpecError::Invalid { key, .. }) => assert_eq!(key, "stages[0].global_batch"),
            other => panic!("wrong result {other:?}"),
        }
    }

    #[test]
    fn statistics_sources_are_named_sources_and_mark_the_plan() {
        let with = |list: &str| {
            GOOD.replacen(
                "sources = [{ name = \"sim\" }, { name = \"real\" }]",
                &format!(
                    "sources = [{{ name = \"sim\" }}, {{ name = \"real\" }}]\nstats_from = {list}"
                ),
                1,
            )
        };
        let j = job(&with("[\"sim\"]")).expect("valid");
        let flags: Vec<(&str, bool)> = j.stages[0]
            .sources
            .iter()
            .map(|s| (s.name.as_str(), s.stats))
            .collect();
        assert_eq!(flags, [("sim", true), ("real", false)]);
        // Unset: every source counts.
        let j = job(GOOD).expect("valid");
        assert!(j.stages[1].sources.iter().all(|s| s.stats));
        match job(&with("[\"sim\", \"web\"]")) {
            Err(SpecError::Invalid { key, message, .. }) => {
                assert_eq!(key, "data.stats_from[1]");
                assert!(message.contains("\"web\""), "{message}");
            }
            other => panic!("wrong result {other:?}"),
        }
    }

    #[test]
    fn schedules_must_increase_and_stay_in_the_stage() {
        let bad = format!("{GOOD}schedules = {{ real = [[0, 0.0], [0, 0.5]] }}\n");
        match job(&bad) {
            Err(SpecError::Invalid { key, .. }) => {
                assert_eq!(key, "stages[1].mixture.schedules.real[1]")
            }
            other => panic!("wrong result {other:?}"),
        }
        // Steps count from 0: a knot at `steps` (10) is past the stage's last step, and is
        // refused at submission rather than when the stage starts.
        let bad = format!("{GOOD}schedules = {{ real = [[0, 0.0], [10, 0.5]] }}\n");
        match job(&bad) {
            Err(SpecError::Invalid { key, message, .. }) => {
                assert_eq!(key, "stages[1].mixture.schedules.real[1]");
                assert!(message.contains("last step 9"), "{message}");
            }
            other => panic!("wrong result {other:?}"),
        }
        let ok = format!("{GOOD}schedules = {{ real = [[0, 0.0], [9, 0.5]] }}\n");
        job(&ok).expect("a knot at the last step is valid");
        let ok = format!("{GOOD}schedules = {{ real = [[0, 0.0], [5, 0.5]] }}\n");
        let j = job(&ok).expect("valid schedule");
        assert_eq!(j.stages[1].mixture[0].schedule, vec![(0, 0.0), (5, 0.5)]);
    }

    #[test]
    fn a_source_must_be_one_the_workers_read() {
        let bad = GOOD.replacen(r#"{ name = "sim" }"#, r#"{ name = "web_vqa" }"#, 1);
        match job(&bad) {
            Err(SpecError::Invalid { key, message, .. }) => {
                assert_eq!(key, "data.sources[0].name");
                assert!(message.contains("web, human, sim and real"), "{message}");
            }
            other => panic!("wrong result {other:?}"),
        }
    }

    #[test]
    fn init_from_resolves_against_the_job_file_and_excludes_stats_from() {
        let text = GOOD.replacen(
            "[model]\nconfig = \"tiny\"\n",
            "[model]\nconfig = \"tiny\"\ninit_from = \"../ckpts/s1-000010\"\n",
            1,
        );
        assert_ne!(text, GOOD, "the fixture has a plain [model] table");
        let j = Job::from_toml(&text, Path::new("job.toml"), Path::new("/base/jobs")).unwrap();
        for st in &j.stages {
            assert_eq!(
                st.model.init_from.as_deref(),
                Some(Path::new("/base/ckpts/s1-000010"))
            );
        }
        let plain = Job::from_toml(GOOD, Path::new("job.toml"), Path::new("/base")).unwrap();
        assert_eq!(plain.stages[0].model.init_from, None);
        let both = text.replacen("sources = [", "stats_from = [\"sim\"]\nsources = [", 1);
        match Job::from_toml(&both, Path::new("job.toml"), Path::new("/base")) {
            Err(SpecError::Invalid { key, .. }) => assert_eq!(key, "data.stats_from"),
            other => panic!("wrong result {other:?}"),
        }
        // refit_keyframes goes to every stage's plan, and only with init_from.
        let refit = text.replacen("init_from =", "refit_keyframes = true\ninit_from =", 1);
        let j = Job::from_toml(&refit, Path::new("job.toml"), Path::new("/base")).unwrap();
        assert!(j
            .stages
            .iter()
            .all(|st| st.model.refit == ["expert.keyframe_ridge."]));
        assert!(plain.stages[0].model.refit.is_empty());
        let alone = GOOD.replacen(
            "[model]\nconfig = \"tiny\"\n",
            "[model]\nconfig = \"tiny\"\nrefit_keyframes = true\n",
            1,
        );
        match Job::from_toml(&alone, Path::new("job.toml"), Path::new("/base")) {
            Err(SpecError::Invalid { key, .. }) => assert_eq!(key, "model.refit_keyframes"),
            other => panic!("wrong result {other:?}"),
        }
    }

    /// Every job file under `examples/` (and `examples/recipe/`) is a valid spec.
    #[test]
    fn examples_are_valid() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
        let mut seen = 0;
        for dir in [root.clone(), root.join("recipe")] {
            for entry in std::fs::read_dir(&dir).expect("examples dir") {
                let path = entry.expect("dir entry").path();
                if path.extension().and_then(|e| e.to_str()) != Some("toml") {
                    continue;
                }
                let j = Job::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                assert!(!j.stages.is_empty(), "{}", path.display());
                seen += 1;
            }
        }
        assert!(seen >= 12, "only {seen} job files found");
    }
}
