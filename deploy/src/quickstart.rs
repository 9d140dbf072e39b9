//! The quickstart's robot-side steps (README's main command, `joyra quickstart [--tiny]`):
//! generate data from the train split's seeds (the G1's demonstrations; `--tiny`: all four
//! sources), write the job spec, hand it to a training callback (the coordinator's local mode
//! — this crate must not train), export the final checkpoint as a signed policy and the
//! untrained baseline of the same model, evaluate both on the sim G1 (val seeds: the gate;
//! test seeds: the report, with the flow-zeroed baseline and the expert's row), gate and
//! promote to a robot runtime running on zenoh in this process, and summarise with the paths
//! of the report and plots.
//!
//! It must not contain the training loop: training is the caller's callback.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use joyra_model::action_space::Embodiment;
use joyra_model::config::ModelConfig;
use joyra_sampler::episode::Source;
use joyra_sampler::splits::Split;
use serde::{Deserialize, Serialize};

use crate::datagen::{generate, GenerateOptions};
use crate::eval::{self, report, EvalOptions};
use crate::promote::{self, Gate};
use crate::runtime::initial_policy_of;
use crate::runtime::policy::{
    export_checkpoint_with, ExportOptions, ExportWeights, Policy, RunSettings,
};
use crate::runtime::robot::{self, PromotionNotice, RobotOptions};
use crate::sim::tasks::{Setting, Task};

/// Errors of the quickstart, by step.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum QuickstartError {
    /// A step failed.
    #[error("quickstart step `{step}`: {why}")]
    Step {
        /// Which step.
        step: &'static str,
        /// Why.
        why: String,
    },
}

fn step<E: std::fmt::Display>(step: &'static str) -> impl Fn(E) -> QuickstartError {
    move |e| QuickstartError::Step {
        step,
        why: e.to_string(),
    }
}

/// How the quickstart runs.
#[derive(Debug, Clone, PartialEq)]
pub struct QuickstartOptions {
    /// Everything goes under this directory.
    pub out_dir: PathBuf,
    /// The CI variant: one task's data, a few training steps, two short trials per task.
    pub tiny: bool,
    /// Seed of data (counted from the train split's first seed), training, and evaluation
    /// (counted from the val and test splits' first seeds).
    pub seed: u64,
    /// Endpoint the local robot runtime listens on.
    pub robot_endpoint: String,
}

/// What the quickstart did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QuickstartSummary {
    /// The data root (one directory per source).
    pub data_dir: PathBuf,
    /// Episodes generated, per source.
    pub episodes: Vec<(String, usize)>,
    /// The job spec handed to training.
    pub job_spec: PathBuf,
    /// The final training checkpoint, if training produced one.
    pub final_checkpoint: Option<PathBuf>,
    /// The evaluated policy export.
    pub policy_dir: PathBuf,
    /// Whether the policy holds trained weights (false: the training runner produced no
    /// model checkpoint, and the freshly initialised policy was evaluated instead).
    pub trained: bool,
    /// A note on what was evaluated.
    pub note: String,
    /// `results.json`, `table.md`, `success.svg`.
    pub report: Vec<PathBuf>,
    /// The rollout recordings.
    pub recordings: PathBuf,
    /// Average success on the test seeds.
    pub average_success: f64,
    /// Average rubric score.
    pub average_score: f64,
    /// The untrained policy's average success on the same test seeds.
    pub untrained_success: f64,
    /// The policy's average success on the validation seeds (the gate's).
    pub val_success: f64,
    /// The untrained policy's there.
    pub val_untrained_success: f64,
    /// The gate's reason.
    pub gate_reason: String,
    /// Whether the gate passed and the robot was told.
    pub promoted: bool,
    /// Swaps the robot runtime applied.
    pub robot_swaps: u64,
    /// The digest the robot ran at the end.
    pub robot_digest: String,
}

/// The four sources' data directories' names (as the job spec names them).
pub const SOURCES: [(Source, &str); 4] = [
    (Source::Web, "web"),
    (Source::Human, "human"),
    (Source::Sim, "sim"),
    (Source::Real, "real"),
];

/// The tasks the full quickstart trains and evaluates (its read-outs are fitted per task).
pub const TASKS: [Task; 3] = [Task::Mouse, Task::Cup, Task::Headphones];

/// Episodes per task of the full quickstart's data.
pub const EPISODES: usize = 200;

/// Training steps of the full quickstart (chosen on the val split: 400 steps reached 73 %
/// averaged over its three tasks, the read-outs alone 20 %).
pub const STEPS: u64 = 400;

/// Generates the data set under `data_dir/<source>`: with `tiny`, one Easy Mouse episode of
/// each of the four sources at 16×16; else the G1 gripper's Easy demonstrations of [`TASKS`]
/// ([`EPISODES`] scenes each, three 64×64 cameras), the data its stage-3 job trains on.
pub fn generate_data(
    data_dir: &Path,
    tiny: bool,
    seed: u64,
) -> Result<Vec<(String, usize)>, QuickstartError> {
    let mut out = Vec::new();
    // Training scenes come from the train split only; evaluation draws val and test.
    let first = Split::Train.first() + seed;
    if !tiny {
        let mut o = GenerateOptions::new(Source::Sim, data_dir.join("sim"));
        o.seed = first;
        o.wrist_cameras = true;
        o.tasks = TASKS.iter().map(|t| t.name().to_string()).collect();
        o.episodes = EPISODES;
        o.settings = vec![Setting::Easy];
        o.embodiments = vec![Embodiment::G1Gripper];
        o.progress = true;
        let r = generate(&o).map_err(step("generate data"))?;
        out.push(("sim".to_string(), r.episodes));
        return Ok(out);
    }
    for (source, name) in SOURCES {
        let mut o = GenerateOptions::new(source, data_dir.join(name));
        o.seed = first;
        o.wrist_cameras = true;
        o.tasks = vec!["mouse".into()];
        o.episodes = 1;
        o.settings = vec![Setting::Easy];
        o.image_size = 16;
        let r = generate(&o).map_err(step("generate data"))?;
        out.push((name.to_string(), r.episodes));
    }
    Ok(out)
}

/// The job spec (coordinator TOML) for `data_dir` and `run_dir`: with `tiny`, stages 1 → 2
/// → 3 of the `tiny` model on the four sources (4 steps each: the plumbing); else the
/// recipe's stage 3 at a quickstart's budget: the `small` model with three cameras, the
/// fitted pixel and keyframe read-outs, the keypose prior, [`STEPS`] flow steps, and the
/// policy run with the gripper gate.
pub fn job_spec(data_dir: &Path, run_dir: &Path, tiny: bool, seed: u64) -> String {
    if !tiny {
        return format!(
            r#"# Written by `joyra quickstart`: the recipe's stage 3 on the G1's Easy demonstrations.
name = "quickstart"
seed = {seed}
run_dir = "{run}"

[model]
config = "small"
[model.overrides]
backbone = {{ n_cameras = 3, sincos_positions = true }}
flow = {{ samples = 2, per_step_action_stats = true }}
readouts.keypoints = {{ count = 8 }}
readouts.keypose = {{ weight = 2, source = "expert" }}
readouts.pixel_ridge = {{ frames = 8000, clusters = 3, route = "task", keyframes = 4800, input_label_noise_m = 0.005, waypoints = true }}
readouts.action_prior = {{ m_per_step = 0.0125, rad_per_step = 0.075 }}

[data]
root = "{data}"
sources = [{{ name = "sim" }}]

[[stages]]
loss = "flow"
steps = {STEPS}
global_batch = 8
micro_batches = 1
weight_decay = 0.01
clip_grad_norm = 1.0
ema_decay = 0.999
lr = {{ peak = 5e-4, warmup_steps = 50, floor = 3e-5 }}
mixture = {{ weights = {{ sim = 1.0 }} }}

[checkpoint]
every_steps = 200
keep_last = 2

[workers]
count = 1
step_timeout_ms = 600000

[policy]
n_action_steps = 8
noise_scale = 0.0
gripper_gate = true
"#,
            run = run_dir.display(),
            data = data_dir.display(),
        );
    }
    let steps = 4;
    format!(
        r#"# Written by `joyra quickstart --tiny`: stages 1 → 2 → 3 on the four generated sources.
name = "quickstart-tiny"
seed = {seed}
run_dir = "{run}"

[model]
config = "tiny"

[data]
root = "{data}"
sources = [{{ name = "web" }}, {{ name = "human" }}, {{ name = "sim" }}, {{ name = "real" }}]

[[stages]]
loss = "nll"
steps = {steps}
global_batch = 8
micro_batches = 2
lr = {{ peak = 1e-3, warmup_steps = 1, floor = 1e-4 }}
mixture = {{ weights = {{ web = 0.4, human = 0.2, sim = 0.4 }} }}

[[stages]]
loss = "nll_flow"
steps = {steps}
global_batch = 8
micro_batches = 2
alpha = 0.5
lr = {{ peak = 5e-4, warmup_steps = 1, floor = 5e-5 }}
mixture = {{ weights = {{ web = 0.1, human = 0.2, sim = 0.3, real = 0.4 }} }}

[[stages]]
loss = "flow"
steps = {steps}
global_batch = 8
micro_batches = 2
lr = {{ peak = 2e-4, warmup_steps = 0, floor = 2e-5 }}
mixture = {{ weights = {{ real = 1.0 }} }}

[checkpoint]
every_steps = {steps}
keep_last = 2
keep_best = 1
best_metric = "loss"

[workers]
count = 1
collective_deadline_ms = 5000
step_timeout_ms = 60000
"#,
        run = run_dir.display(),
        data = data_dir.display(),
    )
}

fn keys(
    dir: &Path,
) -> Result<(ed25519_dalek::SigningKey, ed25519_dalek::VerifyingKey), QuickstartError> {
    joyra_checkpoint::signing::load_or_generate_keypair(dir).map_err(step("load keys"))
}

/// Runs the quickstart. `train` gets the job spec's path and returns the final checkpoint's
/// directory (None if training produced none).
pub fn run(
    opts: &QuickstartOptions,
    train: &mut dyn FnMut(&Path) -> Result<Option<PathBuf>, String>,
) -> Result<QuickstartSummary, QuickstartError> {
    let out = &opts.out_dir;
    std::fs::create_dir_all(out).map_err(step("create output directory"))?;
    let out = std::fs::canonicalize(out).map_err(step("create output directory"))?;
    let (sk, pk) = keys(&out.join("keys"))?;
    let embodiments = [Embodiment::G1Gripper, Embodiment::G1Dexterous];

    tracing::info!(
        "quickstart 1/5: generating data ({})",
        if opts.tiny {
            "web, human, sim, real"
        } else {
            "the G1's Easy demonstrations"
        }
    );
    let data_dir = out.join("data");
    let episodes = generate_data(&data_dir, opts.tiny, opts.seed)?;

    tracing::info!(
        "quickstart 2/5: training locally ({})",
        if opts.tiny {
            "stages 1 → 2 → 3"
        } else {
            "the read-outs' fits, then the flow"
        }
    );
    let spec_path = out.join("job.toml");
    std::fs::write(
        &spec_path,
        job_spec(&data_dir, &out.join("run"), opts.tiny, opts.seed),
    )
    .map_err(step("write job spec"))?;
    let final_checkpoint = train(&spec_path).map_err(step("train"))?;

    tracing::info!("quickstart 3/5: exporting the signed policy");
    let policies = out.join("policies");
    std::fs::create_dir_all(&policies).map_err(step("export policy"))?;
    // How the policy runs: the job's `[policy]` (the full quickstart's reads waypoints and
    // gates its gripper), and the untrained baseline of the same model runs the same way.
    let run_settings = if opts.tiny {
        RunSettings::default()
    } else {
        RunSettings {
            n_action_steps: Some(8),
            noise_scale: Some(0.0),
            gripper_gate: true,
        }
    };
    let cfg = match &final_checkpoint {
        Some(ck) => checkpoint_config(ck).unwrap_or_else(ModelConfig::tiny),
        None => ModelConfig::tiny(),
    };
    let baseline = policies.join(format!("initial-{}-{}", cfg.name, opts.seed));
    if !baseline.exists() {
        initial_policy_of(
            &baseline,
            &cfg,
            &format!("init-{}-{}", cfg.name, opts.seed),
            opts.seed,
            &embodiments,
            &run_settings,
            &sk,
        )
        .map_err(step("export baseline"))?;
    }
    let (policy_dir, trained, note) = match &final_checkpoint {
        Some(ck) => {
            let name = ck
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("final")
                .to_string();
            let dir = policies.join(format!("policy-{name}"));
            if dir.exists() {
                std::fs::remove_dir_all(&dir).map_err(step("export policy"))?;
            }
            let export = ExportOptions {
                weights: ExportWeights::PreferEma,
                run_settings,
            };
            match export_checkpoint_with(ck, &dir, &embodiments, &sk, &export) {
                Ok((_, own)) => (
                    dir,
                    true,
                    if own {
                        format!("trained policy from {}", ck.display())
                    } else {
                        format!("trained weights from {} (identity normalisation, plain tokenizers: the checkpoint carried none)", ck.display())
                    },
                ),
                Err(e) => (
                    baseline.clone(),
                    false,
                    format!("the training runner's checkpoint {} is not a model checkpoint ({e}); evaluated the freshly initialised policy instead", ck.display()),
                ),
            }
        }
        None => (
            baseline.clone(),
            false,
            "training produced no checkpoint; evaluated the freshly initialised policy".into(),
        ),
    };
    if !trained {
        tracing::warn!("{note}");
    }

    tracing::info!(
        "quickstart 4/5: evaluating on the sim G1 (val split: the gate; test split: the report)"
    );
    let eval_opts = |split: Split| {
        let mut eo = EvalOptions::new(Setting::Easy, opts.seed);
        eo.split = Some(split);
        if opts.tiny {
            eo.tasks = vec![Task::Mouse, Task::Cup];
            eo.trials = 2;
            eo.max_ticks = Some(40);
        } else {
            eo.tasks = TASKS.to_vec();
            eo.trials = if split == Split::Test { 20 } else { 10 };
            eo.jobs = 2;
        }
        eo.progress = true;
        eo.command = Some(crate::runtime::cli::command_line());
        eo
    };
    let run_eval =
        |dir: &Path, eo: &EvalOptions| eval::evaluate(dir, &pk, eo).map_err(step("evaluate"));
    // The gate's evidence: the candidate, the untrained policy and the promoted one (if any)
    // on the same validation seeds.
    let val = eval_opts(Split::Val);
    let (val_candidate, _) = run_eval(&policy_dir, &val)?;
    let (val_untrained, _) = run_eval(&baseline, &val)?;
    let promotions_dir = out.join("promotions");
    let current = promote::current_policy_dir(&promotions_dir, "g1-local")
        .map_err(step("promote"))?
        .filter(|d| d.is_dir() && *d != policy_dir);
    let val_promoted = match &current {
        Some(d) => Some(run_eval(d, &val)?.0),
        None => None,
    };
    // The report: test seeds, the policy beside the untrained one and the scripted expert.
    let report_dir = out.join("report");
    let mut test = eval_opts(Split::Test);
    test.record_dir = Some(report_dir.join("rollouts"));
    let (results, timing) = run_eval(&policy_dir, &test)?;
    let paths =
        report::write_report(&report_dir, &results, &timing).map_err(step("write report"))?;
    test.record_dir = None;
    let (untrained, untrained_timing) = run_eval(&baseline, &test)?;
    report::write_report(&report_dir.join("untrained"), &untrained, &untrained_timing)
        .map_err(step("write report"))?;
    // The parts around the learned flow alone (fitted read-outs, prior, phase machine, gate).
    let flow_off = if opts.tiny {
        None
    } else {
        let mut off = test.clone();
        off.flow_off = true;
        let (r, t) = run_eval(&policy_dir, &off)?;
        report::write_report(&report_dir.join("flow-off"), &r, &t).map_err(step("write report"))?;
        Some(r)
    };
    let baselines = write_baselines(&report_dir, &results, flow_off.as_ref(), &untrained)?;

    tracing::info!("quickstart 5/5: promoting to the local robot runtime");
    let robot_opts = RobotOptions {
        name: "g1-local".into(),
        namespace: robot::DEFAULT_NAMESPACE.into(),
        listen: opts.robot_endpoint.clone(),
        zenoh_config: None,
        policy: baseline.clone(),
        key: pk,
        embodiment: Embodiment::G1Gripper,
        task: Task::Mouse,
        setting: Setting::Easy,
        // The robot runs the baseline, then the promoted policy, as the gate evaluated it.
        replan_every: Some(results.replan_every),
        noise_scale: Some(results.noise_scale),
        ensemble: results.ensemble,
        // Episodes of 60 ticks until told to stop: the quickstart stops it once the robot
        // reports the promoted policy running (or a refusal), not after a fixed time.
        episodes: None,
        max_ticks: Some(60),
        realtime: true,
        cache_dir: out.join("robot-cache"),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let robot_thread = std::thread::Builder::new()
        .name("robot-runtime".into())
        .spawn({
            let stop = stop.clone();
            move || robot::run_robot(&robot_opts, stop)
        })
        .map_err(step("start robot runtime"))?;
    let gate = Gate {
        min_success: 0.0,
        beat_promoted_by: 0.0,
    };
    let verdict =
        promote::judge_against(&gate, &val_candidate, &val_untrained, val_promoted.as_ref());
    let (decision, record) = promote::record_decision(
        &promotions_dir,
        "g1-local",
        &policy_dir,
        &val_candidate,
        &gate,
        val_promoted.as_ref().map(|p| p.average_success),
        verdict,
    )
    .map_err(step("promote"))?;
    let expected = Policy::load(&policy_dir, &pk)
        .map_err(step("check robot"))?
        .digest()
        .to_string();
    // Tell the runtime once it answers on its status key (it has loaded its first policy).
    let stop_robot = || stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let ready = wait_for_robot(&opts.robot_endpoint, &|_| true);
    if let Err(e) = ready {
        stop_robot();
        let _ = robot_thread.join();
        return Err(step("start robot runtime")(e));
    }
    if record.is_some() {
        let bytes = std::fs::read(policy_dir.join(joyra_checkpoint::policy::POLICY_MANIFEST_FILE))
            .map_err(step("notify robot"))?;
        use sha2::Digest;
        let notice = PromotionNotice::Promote {
            digest: hex::encode(sha2::Sha256::digest(&bytes)),
            manifest_bytes: bytes.len() as u64,
            path: policy_dir.clone(),
        };
        let link = robot::RobotLink {
            namespace: robot::DEFAULT_NAMESPACE.into(),
            name: "g1-local".into(),
            connect: opts.robot_endpoint.clone(),
            zenoh_config: None,
            signing_key: sk.clone(),
        };
        let sent = robot::send_notice(&link, &notice).and_then(|()| {
            wait_for_robot(&opts.robot_endpoint, &|st| {
                st.digest == expected || !st.refusals.is_empty()
            })
            .map(|_| ())
        });
        if let Err(e) = sent {
            stop_robot();
            let _ = robot_thread.join();
            return Err(step("notify robot")(e));
        }
    }
    stop_robot();
    let robot_report = robot_thread
        .join()
        .map_err(|_| step("robot runtime")("panicked"))?
        .map_err(step("robot runtime"))?;
    if decision.passed && robot_report.digest != expected && policy_dir != baseline {
        return Err(step("check robot")(format!(
            "the robot runs {} after the promotion of {expected}",
            robot_report.digest
        )));
    }
    let summary = QuickstartSummary {
        data_dir,
        episodes,
        job_spec: spec_path,
        final_checkpoint,
        policy_dir,
        trained,
        note,
        report: vec![paths.json, paths.table, paths.chart, baselines],
        recordings: report_dir.join("rollouts"),
        average_success: results.average_success,
        average_score: results.average_score,
        untrained_success: untrained.average_success,
        val_success: val_candidate.average_success,
        val_untrained_success: val_untrained.average_success,
        gate_reason: decision.reason.clone(),
        promoted: decision.passed,
        robot_swaps: robot_report.swaps,
        robot_digest: robot_report.digest,
    };
    let sj = serde_json::to_vec_pretty(&summary).map_err(step("write summary"))?;
    std::fs::write(out.join("summary.json"), sj).map_err(step("write summary"))?;
    Ok(summary)
}

/// The model config a checkpoint's manifest records, if it reads as one.
fn checkpoint_config(ck: &Path) -> Option<ModelConfig> {
    let store = joyra_checkpoint::Store::open(ck.parent()?).ok()?;
    let loaded = store.load(ck.file_name()?.to_str()?).ok()?;
    serde_json::from_value(loaded.manifest().model_config.clone()).ok()
}

/// Polls the local robot's status (`g1-local`) until `done` holds for it, for at most
/// [`ROBOT_WAIT`]: the robot answers once it runs its first policy, and a promotion shows as
/// the new digest (or a refusal). Errors say what it last answered.
fn wait_for_robot(
    endpoint: &str,
    done: &dyn Fn(&robot::RobotStatus) -> bool,
) -> Result<robot::RobotStatus, String> {
    let start = std::time::Instant::now();
    let mut last = String::from("no answer");
    while start.elapsed() < ROBOT_WAIT {
        match robot::query_status("g1-local", endpoint) {
            Ok(st) if done(&st) => return Ok(st),
            Ok(st) => last = format!("running {} after {} ticks", st.digest, st.ticks),
            Err(e) => last = e,
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    Err(format!(
        "the local robot did not get there in {} s: {last}",
        ROBOT_WAIT.as_secs()
    ))
}

/// How long the quickstart waits for its local robot to come up, and then to swap.
const ROBOT_WAIT: std::time::Duration = std::time::Duration::from_secs(60);

/// Writes `baselines.md`: the policy beside the untrained policy and the scripted expert on
/// the same test seeds, with Wilson intervals.
fn write_baselines(
    report_dir: &Path,
    policy: &eval::EvalResults,
    flow_off: Option<&eval::EvalResults>,
    untrained: &eval::EvalResults,
) -> Result<PathBuf, QuickstartError> {
    let row = |label: &str, results: &str| eval::tables::RowSpec {
        label: label.into(),
        results: results.into(),
    };
    let mut rows = vec![row("quickstart policy", "results.json")];
    let mut results = vec![policy.clone()];
    if let Some(r) = flow_off {
        rows.push(row(
            "its read-outs, prior, phase machine and gate alone (flow output zeroed)",
            "flow-off/results.json",
        ));
        results.push(r.clone());
    }
    rows.push(row(
        "untrained policy (same config, seeded init)",
        "untrained/results.json",
    ));
    results.push(untrained.clone());
    let spec = eval::tables::TableSpec {
        title: "The quickstart's policy and its baselines (test split)".into(),
        caption: String::new(),
        rows,
        expert_row: true,
    };
    let md = eval::tables::render_table(&spec, &results);
    let path = report_dir.join("baselines.md");
    std::fs::write(&path, md).map_err(step("write report"))?;
    Ok(path)
}

/// The summary as the terminal shows it.
pub fn print_summary(s: &QuickstartSummary) {
    println!("joyra quickstart — done");
    println!("  data:        {} ({:?})", s.data_dir.display(), s.episodes);
    println!("  job spec:    {}", s.job_spec.display());
    if let Some(c) = &s.final_checkpoint {
        println!("  checkpoint:  {}", c.display());
    }
    println!("  policy:      {} ({})", s.policy_dir.display(), s.note);
    println!(
        "  evaluation:  test split: average success {:.1}% (untrained {:.1}%), rubric score {:.1}%",
        100.0 * s.average_success,
        100.0 * s.untrained_success,
        100.0 * s.average_score
    );
    for p in &s.report {
        println!("  report:      {}", p.display());
    }
    println!("  recordings:  {}", s.recordings.display());
    println!(
        "  gate (val):  {:.1}% against the untrained policy's {:.1}%: {}",
        100.0 * s.val_success,
        100.0 * s.val_untrained_success,
        s.gate_reason
    );
    println!(
        "  promotion:   {} · robot swaps {} · robot runs {}",
        if s.promoted { "passed" } else { "refused" },
        s.robot_swaps,
        &s.robot_digest[..s.robot_digest.len().min(16)]
    );
}
