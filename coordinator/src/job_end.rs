//! The end of a job: its `[evaluation]` and `[promotion]` (the job spec's gates) run on the
//! final checkpoint, as a Ray Train user's post-fit evaluation would — export the checkpoint as
//! a signed policy, evaluate it on the sim G1 (the deploy crate's evaluation, the robot's own
//! control loop), and, when a robot is named, gate and promote it there (the deploy crate's
//! [`evaluate_and_promote`], every decision logged with its evaluation).
//!
//! It must not evaluate or gate by itself: every step is the deploy crate's; this module only
//! turns the job spec into their options.

use std::path::{Path, PathBuf};

use joyra_checkpoint::signing::{
    load_or_generate_keypair, load_signing_key, load_verifying_key, PUBLIC_KEY_FILE,
};
use joyra_deploy::eval::{self, report, EvalOptions};
use joyra_deploy::promote::{evaluate_and_promote, Gate};
use joyra_deploy::runtime::cli::parse_tasks;
use joyra_deploy::runtime::policy::{export_checkpoint_with, ExportOptions};
use joyra_model::action_space::Embodiment;

use crate::spec::Job;

/// An error at the end of a job, naming the step.
#[derive(Debug, thiserror::Error)]
#[error("job end, {step}: {why}")]
pub struct JobEndError {
    /// Which step (`keys`, `export`, `evaluate`, `promote`, `[evaluation]`).
    pub step: &'static str,
    /// Why.
    pub why: String,
}

fn fail<E: std::fmt::Display>(step: &'static str) -> impl Fn(E) -> JobEndError {
    move |e| JobEndError {
        step,
        why: e.to_string(),
    }
}

/// How the end of a job runs (the command line's choices beside the spec's).
#[derive(Debug, Clone, Default)]
pub struct JobEndOptions {
    /// Secret key to sign the policy with; default `<run_dir>/keys/joyra-signing.key`,
    /// generated on first use.
    pub signing_key: Option<PathBuf>,
    /// Promote to this robot when the gate passes (none: evaluate only).
    pub robot: Option<String>,
    /// The promotion log directory (default `<run_dir>/promotions`).
    pub promotions_dir: Option<PathBuf>,
    /// Tell a running robot runtime at this zenoh endpoint.
    pub robot_endpoint: Option<String>,
    /// Actions executed per chunk before re-planning; `None`: the job's `[policy]
    /// n_action_steps`, else 4.
    pub replan_every: Option<usize>,
    /// Evaluation threads.
    pub jobs: usize,
}

/// What the end of a job did.
#[derive(Debug, Clone, PartialEq)]
pub struct JobEndSummary {
    /// The signed policy export.
    pub policy_dir: PathBuf,
    /// The evaluation report directory.
    pub report_dir: PathBuf,
    /// Average success over the evaluated tasks, 0–1.
    pub average_success: f64,
    /// `Some(passed)` when a robot was named and the gate ran.
    pub promoted: Option<bool>,
}

fn keys(
    job: &Job,
    opts: &JobEndOptions,
) -> Result<(ed25519_dalek::SigningKey, ed25519_dalek::VerifyingKey), JobEndError> {
    let Some(secret) = &opts.signing_key else {
        return load_or_generate_keypair(&job.run_dir.join("keys")).map_err(fail("keys"));
    };
    let sk = load_signing_key(secret).map_err(fail("keys"))?;
    let public = secret.with_file_name(PUBLIC_KEY_FILE);
    let pk = if public.exists() {
        load_verifying_key(&public).map_err(fail("keys"))?
    } else {
        sk.verifying_key()
    };
    if pk != sk.verifying_key() {
        return Err(JobEndError {
            step: "keys",
            why: format!(
                "{} is not the public half of {}",
                public.display(),
                secret.display()
            ),
        });
    }
    Ok((sk, pk))
}

/// The evaluation options of `job`'s `[evaluation]` (None when it has none).
pub fn eval_options(job: &Job, opts: &JobEndOptions) -> Result<Option<EvalOptions>, JobEndError> {
    let Some(e) = &job.evaluation else {
        return Ok(None);
    };
    let setting = joyra_deploy::datagen::rollout::parse_setting(&e.setting)
        .map_err(fail("[evaluation] setting"))?;
    let mut eo = EvalOptions::new(setting, e.seed);
    let split: joyra_sampler::splits::Split =
        e.split.parse().map_err(fail("[evaluation] split"))?;
    if split == joyra_sampler::splits::Split::Train {
        return Err(fail("[evaluation] split")(
            "train: its seeds are for data generation; use val or test".to_string(),
        ));
    }
    eo.split = Some(split);
    if !e.tasks.is_empty() {
        eo.tasks = parse_tasks(&e.tasks.join(",")).map_err(fail("[evaluation] tasks"))?;
    }
    eo.trials = e.trials as usize;
    eo.replan_every = opts.replan_every.map(|r| r.max(1));
    eo.jobs = opts.jobs.max(1);
    eo.progress = true;
    // The results record the command that asked for the evaluation: the job's own.
    eo.command = Some(joyra_deploy::runtime::cli::command_line());
    Ok(Some(eo))
}

/// Runs `job`'s `[evaluation]` (and `[promotion]` when `opts.robot` is set) on the checkpoint
/// at `checkpoint`. Returns None when the spec asks for no evaluation.
pub fn run(
    job: &Job,
    checkpoint: &Path,
    opts: &JobEndOptions,
) -> Result<Option<JobEndSummary>, JobEndError> {
    let Some(mut eo) = eval_options(job, opts)? else {
        return Ok(None);
    };
    let (sk, pk) = keys(job, opts)?;
    let name = checkpoint
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("final");
    let policy_dir = job.run_dir.join("policies").join(name);
    if policy_dir.exists() {
        std::fs::remove_dir_all(&policy_dir).map_err(fail("export"))?;
    }
    if let Some(parent) = policy_dir.parent() {
        std::fs::create_dir_all(parent).map_err(fail("export"))?;
    }
    let embodiments = [Embodiment::G1Gripper, Embodiment::G1Dexterous];
    let export = ExportOptions {
        run_settings: job.spec.policy,
        ..ExportOptions::default()
    };
    export_checkpoint_with(checkpoint, &policy_dir, &embodiments, &sk, &export)
        .map_err(fail("export"))?;
    let report_dir = job.run_dir.join("eval").join(name);
    eo.record_dir = Some(report_dir.join("rollouts"));
    let (average_success, promoted) = match &opts.robot {
        Some(robot) => {
            // No `[promotion]`: a gate that passes anything (the operator named the robot).
            let gate = job.promotion.map_or(
                Gate {
                    min_success: 0.0,
                    beat_promoted_by: 0.0,
                },
                |p| Gate {
                    min_success: p.min_success,
                    beat_promoted_by: p.beat_promoted_by,
                },
            );
            let promotions = opts
                .promotions_dir
                .clone()
                .unwrap_or_else(|| job.run_dir.join("promotions"));
            let link =
                opts.robot_endpoint
                    .as_ref()
                    .map(|ep| joyra_deploy::runtime::robot::RobotLink {
                        namespace: joyra_deploy::runtime::robot::DEFAULT_NAMESPACE.into(),
                        name: robot.to_string(),
                        connect: ep.clone(),
                        zenoh_config: None,
                        signing_key: sk.clone(),
                    });
            let auto = evaluate_and_promote(
                &policy_dir,
                &pk,
                &eo,
                &report_dir,
                &promotions,
                robot,
                &gate,
                link.as_ref(),
            )
            .map_err(fail("promote"))?;
            (
                auto.decision.evaluation.average_success,
                Some(auto.decision.passed),
            )
        }
        None => {
            let (results, timing) =
                eval::evaluate(&policy_dir, &pk, &eo).map_err(fail("evaluate"))?;
            report::write_report(&report_dir, &results, &timing).map_err(fail("evaluate"))?;
            (results.average_success, None)
        }
    };
    Ok(Some(JobEndSummary {
        policy_dir,
        report_dir,
        average_success,
        promoted,
    }))
}
