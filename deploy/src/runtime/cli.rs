//! The command lines of the robot side: `joyra policy eval`, `joyra robot promote`, `joyra robot rollback`,
//! `joyra robot`, `joyra policy dagger` and `joyra policy init` (clap derive structs plus `run_*` functions the
//! `joyra` binary calls).
//!
//! It must not hold logic of its own beyond parsing and printing.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use joyra_model::action_space::Embodiment;

use crate::eval::keypose_oracle::OracleMode;
use crate::eval::{self, report, EvalOptions, EvalResults};
use crate::promote::{self, Gate};
use crate::runtime::robot::{self, PromotionNotice, RobotOptions};
use crate::sim::tasks::{Setting, Task};

/// Errors of the robot-side commands.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CliError {
    /// A bad argument.
    #[error("{arg}: {why}")]
    Arg {
        /// Which.
        arg: &'static str,
        /// Why.
        why: String,
    },
    /// Evaluation failed.
    #[error(transparent)]
    Eval(#[from] eval::EvalError),
    /// Promotion failed.
    #[error(transparent)]
    Promote(#[from] promote::PromoteError),
    /// The policy failed.
    #[error(transparent)]
    Policy(#[from] crate::runtime::policy::PolicyError),
    /// A key could not be read.
    #[error("key: {0}")]
    Key(#[from] joyra_checkpoint::Error),
    /// The robot process or the notice failed.
    #[error("robot: {0}")]
    Robot(String),
    /// A DAgger collection failed.
    #[error(transparent)]
    Dagger(#[from] crate::dagger::DaggerError),
}

/// Parses `all` or a comma-separated task list.
pub fn parse_tasks(s: &str) -> Result<Vec<Task>, CliError> {
    if s == "all" {
        return Ok(Task::ALL.to_vec());
    }
    s.split(',')
        .map(|t| {
            crate::datagen::rollout::parse_task(t.trim()).map_err(|e| CliError::Arg {
                arg: "--tasks",
                why: e.to_string(),
            })
        })
        .collect()
}

fn parse_setting(s: &str) -> Result<Setting, CliError> {
    crate::datagen::rollout::parse_setting(s).map_err(|e| CliError::Arg {
        arg: "--setting",
        why: e.to_string(),
    })
}

fn parse_embodiment(s: &str) -> Result<Embodiment, CliError> {
    Embodiment::from_name(s).ok_or_else(|| CliError::Arg {
        arg: "--embodiment",
        why: format!("unknown embodiment {s:?}"),
    })
}

/// `joyra policy eval POLICY_DIR --tasks all --setting easy --trials 20 --seed S`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// The policy export directory.
    pub policy: PathBuf,
    /// Public key (SPKI PEM) the policy must be signed with.
    #[arg(long)]
    pub key: PathBuf,
    /// `all` or a comma-separated list of tasks.
    #[arg(long, default_value = "all")]
    pub tasks: String,
    /// `easy` or `hard`.
    #[arg(long, default_value = "easy")]
    pub setting: String,
    /// Trials per task.
    #[arg(long, default_value_t = 20)]
    pub trials: usize,
    /// Base seed; with `--split`, counted from the split's first seed (`--split test --seed
    /// 0` draws seeds 5000, 5001, …).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The seed split to draw scenes from: `val` (every development decision) or `test`
    /// (reported tables). Refused for a policy trained on any seed of it. Left out: plain
    /// seeds from `--seed`, refused where the policy was trained on one of them.
    #[arg(long, value_name = "val|test")]
    pub split: Option<String>,
    /// Zero the learned flow's output: what the policy's hand-written and fitted parts (read-
    /// outs, prior, phase machine, gripper gate) do alone, a baseline row.
    #[arg(long)]
    pub flow_off: bool,
    /// Embodiment.
    #[arg(long, default_value = "g1_gripper")]
    pub embodiment: String,
    /// Cut trials at this many ticks.
    #[arg(long)]
    pub max_ticks: Option<u64>,
    /// How the policy runs.
    #[command(flatten)]
    pub inference: InferenceArgs,
    /// Worker threads (results do not depend on it).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Report directory.
    #[arg(long, default_value = "eval-report")]
    pub out: PathBuf,
    /// Skip the MCAP recordings.
    #[arg(long)]
    pub no_record: bool,
    /// The keypose oracle, a diagnostic: `measure` reports the pixel read-out's error against
    /// the label the demonstration of each scene gives at the policy's own states; `use`
    /// also gives the expert that label in place of the read-out's (what a perfect read-out
    /// would give the closed loop; the table says it is not the policy's score).
    #[arg(long, default_value = "off", value_name = "off|measure|use")]
    pub keypose_oracle: String,
}

/// How a policy runs: the flags `joyra policy eval` and `joyra robot` (and through eval, `joyra
/// promote`) share. Each left out takes the policy's own setting (its model config's
/// `n_action_steps` and `inference_noise_scale`, written by `policy-export`), else the
/// runtime's default (re-plan every 4, noise scale 1, no ensembling).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct InferenceArgs {
    /// Actions executed per chunk before re-planning. Default: the policy's
    /// `n_action_steps` (`policy-export --n-action-steps`), else 4; on the robot, the policy
    /// running when an episode starts.
    #[arg(long, value_name = "N")]
    pub replan_every: Option<usize>,
    /// Scale of the flow's starting noise, for every policy run (on the robot, the first and
    /// each promoted one): 1 samples the learned distribution of chunks, 0 takes its centre.
    /// Default: each policy's `inference_noise_scale`, else 1.
    #[arg(long, value_name = "S")]
    pub noise_scale: Option<f32>,
    /// Temporal ensembling (ACT): execute the weighted mean of every chunk planned for a tick,
    /// the k-th plan weighted exp(-M·k), oldest first. Off unless given.
    #[arg(long, value_name = "M")]
    pub ensemble: Option<f64>,
}

impl InferenceArgs {
    /// Checks the values, naming the flag that is wrong.
    pub fn check(&self) -> Result<(), CliError> {
        use crate::runtime::control::{check_ensemble, check_noise_scale};
        if self.replan_every == Some(0) {
            return Err(CliError::Arg {
                arg: "--replan-every",
                why: "must be at least 1".into(),
            });
        }
        if let Some(s) = self.noise_scale {
            check_noise_scale(s).map_err(|why| CliError::Arg {
                arg: "--noise-scale",
                why,
            })?;
        }
        if let Some(m) = self.ensemble {
            check_ensemble(m).map_err(|why| CliError::Arg {
                arg: "--ensemble",
                why,
            })?;
        }
        Ok(())
    }
}

impl EvalArgs {
    /// The evaluation options these arguments describe.
    pub fn options(&self) -> Result<EvalOptions, CliError> {
        let mut o = EvalOptions::new(parse_setting(&self.setting)?, self.seed);
        o.tasks = parse_tasks(&self.tasks)?;
        o.trials = self.trials;
        o.embodiment = parse_embodiment(&self.embodiment)?;
        o.max_ticks = self.max_ticks;
        self.inference.check()?;
        o.replan_every = self.inference.replan_every;
        o.noise_scale = self.inference.noise_scale;
        o.ensemble = self.inference.ensemble;
        o.keypose_oracle =
            OracleMode::parse(&self.keypose_oracle).map_err(|why| CliError::Arg {
                arg: "--keypose-oracle",
                why,
            })?;
        o.split = self
            .split
            .as_deref()
            .map(str::parse)
            .transpose()
            .map_err(|why| CliError::Arg {
                arg: "--split",
                why,
            })?;
        o.flow_off = self.flow_off;
        o.command = Some(command_line());
        o.jobs = self.jobs;
        o.record_dir = (!self.no_record).then(|| self.out.join("rollouts"));
        o.progress = true;
        Ok(o)
    }
}

/// This process's command line as a shell would take it back (`joyra` for the program,
/// arguments quoted where they need it).
pub fn command_line() -> String {
    let mut parts = vec!["joyra".to_string()];
    for a in std::env::args().skip(1) {
        let plain = !a.is_empty()
            && a.chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_./=,:+@".contains(c));
        parts.push(if plain {
            a
        } else {
            format!("'{}'", a.replace('\'', r"'\''"))
        });
    }
    parts.join(" ")
}

/// `joyra policy dagger POLICY --key KEY --out DIR`: the policy drives, the scripted expert takes
/// over, and every takeover the expert finishes is written as a `sim` episode
/// ([`crate::dagger`]).
#[derive(Debug, Clone, clap::Args)]
pub struct DaggerArgs {
    /// The policy export directory.
    pub policy: PathBuf,
    /// Public key (SPKI PEM) the policy must be signed with.
    #[arg(long)]
    pub key: PathBuf,
    /// `all` or a comma-separated list of tasks.
    #[arg(long, default_value = "all")]
    pub tasks: String,
    /// `easy` or `hard`.
    #[arg(long, default_value = "easy")]
    pub setting: String,
    /// Policy rollouts per task (rollout i runs scene seed seed + i).
    #[arg(long, default_value_t = 16)]
    pub rollouts: usize,
    /// Base scene seed; keep it apart from the evaluation seeds (0, 1, …) and the
    /// demonstrations' seeds.
    #[arg(long, default_value_t = 60_000)]
    pub seed: u64,
    /// Takeovers per rollout.
    #[arg(long, default_value_t = 3)]
    pub takeovers: usize,
    /// Takeover ticks fall in the first this fraction of the task's tick budget (0–1].
    #[arg(long, default_value_t = 0.5)]
    pub takeover_until: f64,
    /// Embodiment.
    #[arg(long, default_value = "g1_gripper")]
    pub embodiment: String,
    /// How the policy runs.
    #[command(flatten)]
    pub inference: InferenceArgs,
    /// Worker threads (results do not depend on it).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Output directory (a source directory: point a job's `sim` source at it).
    #[arg(long)]
    pub out: PathBuf,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

impl DaggerArgs {
    /// The collection options these arguments describe.
    pub fn options(&self) -> Result<crate::dagger::DaggerOptions, CliError> {
        let mut o =
            crate::dagger::DaggerOptions::new(parse_setting(&self.setting)?, self.out.clone());
        o.tasks = parse_tasks(&self.tasks)?;
        o.rollouts = self.rollouts;
        o.seed = self.seed;
        o.takeovers = self.takeovers;
        // Checked with the other collection options in `dagger::collect`.
        o.takeover_until = self.takeover_until;
        o.embodiment = parse_embodiment(&self.embodiment)?;
        self.inference.check()?;
        o.replan_every = self.inference.replan_every;
        o.noise_scale = self.inference.noise_scale;
        o.ensemble = self.inference.ensemble;
        o.jobs = self.jobs;
        o.progress = !self.quiet;
        Ok(o)
    }
}

/// Runs `joyra policy dagger` and prints what it wrote.
pub fn run_dagger(args: &DaggerArgs) -> Result<crate::dagger::DaggerReport, CliError> {
    let key = joyra_checkpoint::signing::load_verifying_key(&args.key)?;
    let r = crate::dagger::collect(&args.policy, &key, &args.options()?)?;
    println!(
        "dagger: {} rollouts, {} recovery episodes, {} frames in {} files, {:.1} s; takeovers not written: {} the expert did not finish, {} while holding, {} after the episode ended",
        r.rollouts,
        r.episodes,
        r.frames,
        r.files.len(),
        r.seconds,
        r.expert_failed,
        r.skipped_holding,
        r.after_end
    );
    for f in &r.files {
        println!("  {}", f.display());
    }
    Ok(r)
}

/// Runs `joyra policy eval`; returns the results and the report paths.
pub fn run_eval(args: &EvalArgs) -> Result<(EvalResults, report::ReportPaths), CliError> {
    let key = joyra_checkpoint::signing::load_verifying_key(&args.key)?;
    let (results, timing) = eval::evaluate(&args.policy, &key, &args.options()?)?;
    let paths = report::write_report(&args.out, &results, &timing)?;
    println!("{}", report::markdown_table(&results));
    println!(
        "ticks {} · tick latency p50 {} µs p99 {} µs · {:.1} s",
        timing.ticks, timing.tick_p50_us, timing.tick_p99_us, timing.wall_s
    );
    println!(
        "report: {} {} {}",
        paths.json.display(),
        paths.table.display(),
        paths.chart.display()
    );
    Ok((results, paths))
}

/// `joyra policy tables --results docs/results --page docs/results.md [--check]`.
#[derive(Debug, Clone, clap::Args)]
pub struct TablesArgs {
    /// The directory of tables (one sub-directory per table: `table.toml` and its rows'
    /// `results.json` files).
    #[arg(long, default_value = "docs/results")]
    pub results: PathBuf,
    /// The Markdown page whose `<!-- table: NAME -->` … `<!-- end table -->` sections hold them.
    #[arg(long, default_value = "docs/results.md")]
    pub page: PathBuf,
    /// Write nothing; fail unless the page already holds what the JSON renders to.
    #[arg(long)]
    pub check: bool,
}

/// Runs `joyra policy tables`.
pub fn run_tables(args: &TablesArgs) -> Result<(), CliError> {
    let page = std::fs::read_to_string(&args.page).map_err(|e| CliError::Arg {
        arg: "--page",
        why: format!("{}: {e}", args.page.display()),
    })?;
    let rendered = eval::tables::render_page(&page, &args.results)?;
    if args.check {
        if rendered != page {
            return Err(CliError::Arg {
                arg: "--check",
                why: format!(
                    "{} differs from what {} renders to; run `joyra policy tables` to rewrite it",
                    args.page.display(),
                    args.results.display()
                ),
            });
        }
        println!(
            "{}: the tables match {}",
            args.page.display(),
            args.results.display()
        );
    } else if rendered != page {
        std::fs::write(&args.page, &rendered).map_err(|e| CliError::Arg {
            arg: "--page",
            why: format!("{}: {e}", args.page.display()),
        })?;
        println!("rewrote the tables of {}", args.page.display());
    } else {
        println!("{}: already up to date", args.page.display());
    }
    Ok(())
}

/// `joyra robot promote POLICY_DIR --robot NAME`: evaluate, gate, promote, notify.
#[derive(Debug, Clone, clap::Args)]
pub struct PromoteArgs {
    /// The evaluation to run (policy, key, tasks, …).
    #[command(flatten)]
    pub eval: EvalArgs,
    /// The robot target.
    #[arg(long)]
    pub robot: String,
    /// Promotions directory.
    #[arg(long, default_value = "promotions")]
    pub promotions: PathBuf,
    /// Minimum average success, 0–1.
    #[arg(long, default_value_t = 0.0)]
    pub min_success: f64,
    /// Margin over the promoted policy's average success, 0–1.
    #[arg(long, default_value_t = 0.0)]
    pub beat_promoted_by: f64,
    /// How to tell a running robot runtime.
    #[command(flatten)]
    pub notify: NotifyArgs,
}

/// How `promote` and `rollback` tell a running robot runtime: a signed, sequenced notice.
#[derive(Debug, Clone, clap::Args)]
pub struct NotifyArgs {
    /// Endpoint of a running robot runtime to notify (e.g. `tcp/127.0.0.1:7447`).
    #[arg(long)]
    pub notify: Option<String>,
    /// The secret key notices are signed with (the one that signs policies); needed with
    /// `--notify`.
    #[arg(long)]
    pub signing_key: Option<PathBuf>,
    /// The robot's key namespace.
    #[arg(long, default_value = robot::DEFAULT_NAMESPACE)]
    pub namespace: String,
    /// A zenoh JSON5 file to connect with (TLS certificates; see docs/security.md).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
}

impl NotifyArgs {
    /// The link to robot `name`, when `--notify` is given.
    pub fn link(&self, name: &str) -> Result<Option<robot::RobotLink>, CliError> {
        let Some(connect) = &self.notify else {
            return Ok(None);
        };
        let Some(key) = &self.signing_key else {
            return Err(CliError::Arg {
                arg: "--signing-key",
                why: "--notify sends a signed notice: name the secret key to sign it with".into(),
            });
        };
        Ok(Some(robot::RobotLink {
            namespace: self.namespace.clone(),
            name: name.to_string(),
            connect: connect.clone(),
            zenoh_config: self.zenoh_config.clone(),
            signing_key: joyra_checkpoint::signing::load_signing_key(key)?,
        }))
    }
}

/// Runs `joyra robot promote`; returns whether it passed.
pub fn run_promote(args: &PromoteArgs) -> Result<bool, CliError> {
    let (results, _) = run_eval(&args.eval)?;
    let gate = Gate {
        min_success: args.min_success,
        beat_promoted_by: args.beat_promoted_by,
    };
    let (decision, record) = promote::promote(
        &args.promotions,
        &args.robot,
        &args.eval.policy,
        &results,
        &gate,
    )?;
    println!(
        "{}: {}",
        if decision.passed {
            "PROMOTED"
        } else {
            "REFUSED"
        },
        decision.reason
    );
    let link = args.notify.link(&args.robot)?;
    if let (Some(_), Some(link)) = (record, &link) {
        notify_promote(link, &args.eval.policy)?;
    }
    Ok(decision.passed)
}

/// Tells the robot `link` names to load the policy at `dir` (a signed notice).
pub fn notify_promote(link: &robot::RobotLink, dir: &std::path::Path) -> Result<(), CliError> {
    let mpath = dir.join(joyra_checkpoint::policy::POLICY_MANIFEST_FILE);
    let bytes =
        std::fs::read(&mpath).map_err(|e| CliError::Robot(format!("{}: {e}", mpath.display())))?;
    use sha2::Digest;
    let notice = PromotionNotice::Promote {
        digest: hex::encode(sha2::Sha256::digest(&bytes)),
        manifest_bytes: bytes.len() as u64,
        path: std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf()),
    };
    robot::send_notice(link, &notice).map_err(CliError::Robot)
}

/// `joyra robot rollback --robot NAME`.
#[derive(Debug, Clone, clap::Args)]
pub struct RollbackArgs {
    /// The robot target.
    #[arg(long)]
    pub robot: String,
    /// Promotions directory.
    #[arg(long, default_value = "promotions")]
    pub promotions: PathBuf,
    /// Why.
    #[arg(long, default_value = "operator rollback")]
    pub reason: String,
    /// How to tell a running robot runtime.
    #[command(flatten)]
    pub notify: NotifyArgs,
}

/// Runs `joyra robot rollback`.
pub fn run_rollback(args: &RollbackArgs) -> Result<(), CliError> {
    let link = args.notify.link(&args.robot)?;
    let r = promote::rollback(&args.promotions, &args.robot, &args.reason)?;
    println!("{} now runs {} (seq {})", r.target, r.checkpoint, r.seq);
    if let Some(link) = &link {
        robot::send_notice(link, &PromotionNotice::Rollback).map_err(CliError::Robot)?;
    }
    Ok(())
}

/// `joyra robot run --sim g1 --name NAME --policy DIR --key PUB`.
#[derive(Debug, Clone, clap::Args)]
pub struct RobotArgs {
    /// The simulated robot (`g1`).
    #[arg(long, default_value = "g1")]
    pub sim: String,
    /// The robot's name.
    #[arg(long)]
    pub name: String,
    /// Endpoint to listen on.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub listen: String,
    /// The key namespace (notices for another are refused).
    #[arg(long, default_value = robot::DEFAULT_NAMESPACE)]
    pub namespace: String,
    /// A zenoh JSON5 file the session starts from: TLS certificates and access control
    /// (`joyra keys cluster` writes one; see docs/security.md).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// The policy to start with.
    #[arg(long)]
    pub policy: PathBuf,
    /// Public key promotions must be signed with.
    #[arg(long)]
    pub key: PathBuf,
    /// The task to run.
    #[arg(long, default_value = "mouse")]
    pub task: String,
    /// `easy` or `hard`.
    #[arg(long, default_value = "easy")]
    pub setting: String,
    /// How the policy runs.
    #[command(flatten)]
    pub inference: InferenceArgs,
    /// Stop after this many episodes.
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Cut each episode at this many ticks.
    #[arg(long)]
    pub max_ticks: Option<u64>,
    /// Run as fast as possible instead of at the control rate.
    #[arg(long)]
    pub fast: bool,
    /// Where streamed policies are stored.
    #[arg(long, default_value = "robot-cache")]
    pub cache_dir: PathBuf,
}

/// Runs `joyra robot` until its episodes are done (or forever).
pub fn run_robot(args: &RobotArgs) -> Result<(), CliError> {
    if args.sim != "g1" {
        return Err(CliError::Arg {
            arg: "--sim",
            why: format!("{:?}: only `g1` is simulated", args.sim),
        });
    }
    args.inference.check()?;
    let opts = RobotOptions {
        name: args.name.clone(),
        namespace: args.namespace.clone(),
        listen: args.listen.clone(),
        zenoh_config: args.zenoh_config.clone(),
        policy: args.policy.clone(),
        key: joyra_checkpoint::signing::load_verifying_key(&args.key)?,
        embodiment: Embodiment::G1Gripper,
        task: crate::datagen::rollout::parse_task(&args.task).map_err(|e| CliError::Arg {
            arg: "--task",
            why: e.to_string(),
        })?,
        setting: parse_setting(&args.setting)?,
        replan_every: args.inference.replan_every,
        noise_scale: args.inference.noise_scale,
        ensemble: args.inference.ensemble,
        episodes: args.episodes,
        max_ticks: args.max_ticks,
        realtime: !args.fast,
        cache_dir: args.cache_dir.clone(),
    };
    let r = robot::run_robot(&opts, Arc::new(AtomicBool::new(false))).map_err(CliError::Robot)?;
    println!(
        "ticks {} late {} swaps {} running {}",
        r.ticks, r.late_ticks, r.swaps, r.digest
    );
    Ok(())
}

/// `joyra policy init OUT --key-dir DIR`: a signed export of a freshly initialised policy.
#[derive(Debug, Clone, clap::Args)]
pub struct PolicyInitArgs {
    /// Output directory (must not exist).
    pub out: PathBuf,
    /// Private key (PKCS#8 PEM) to sign with.
    #[arg(long)]
    pub signing_key: PathBuf,
    /// Model config name.
    #[arg(long, default_value = "tiny")]
    pub config: String,
    /// Init seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The untrained baseline of this policy export: its model config (add-ons included,
    /// nothing fitted) and run settings, in place of `--config`.
    #[arg(long, conflicts_with = "config")]
    pub like: Option<PathBuf>,
}

/// Reads `file` of the policy export `dir` as JSON.
fn read_export_json<T: serde::de::DeserializeOwned>(dir: &Path, file: &str) -> Result<T, CliError> {
    let path = dir.join(file);
    let text = std::fs::read_to_string(&path).map_err(|e| CliError::Arg {
        arg: "--like",
        why: format!("cannot read {}: {e}", path.display()),
    })?;
    serde_json::from_str(&text).map_err(|e| CliError::Arg {
        arg: "--like",
        why: format!("{} is not a policy export's {file}: {e}", path.display()),
    })
}

/// Runs `joyra policy init`.
pub fn run_policy_init(args: &PolicyInitArgs) -> Result<String, CliError> {
    let key = joyra_checkpoint::signing::load_signing_key(&args.signing_key)?;
    if let Some(like) = &args.like {
        let cfg: joyra_model::config::ModelConfig = read_export_json(like, "model_config.json")?;
        let settings: crate::runtime::policy::RunSettings =
            read_export_json(like, "run_settings.json")?;
        let d = crate::runtime::initial_policy_of(
            &args.out,
            &cfg,
            &format!("init-{}-{}", cfg.name, args.seed),
            args.seed,
            &[Embodiment::G1Gripper, Embodiment::G1Dexterous],
            &settings,
            &key,
        )?;
        println!("{} {}", args.out.display(), d);
        return Ok(d);
    }
    let d = crate::runtime::initial_policy(
        &args.out,
        &args.config,
        args.seed,
        &[Embodiment::G1Gripper, Embodiment::G1Dexterous],
        &key,
    )?;
    println!("{} {}", args.out.display(), d);
    Ok(d)
}

/// `joyra policy export CKPT_DIR OUT --signing-key KEY`: a trained checkpoint (a directory of
/// a checkpoint store, e.g. `<run_dir>/checkpoints/s3-002000`) as a signed policy export that
/// `joyra policy eval`, `joyra robot promote` and the robot runtime load.
#[derive(Debug, Clone, clap::Args)]
pub struct PolicyExportArgs {
    /// The checkpoint directory.
    pub checkpoint: PathBuf,
    /// Output directory (must not exist).
    pub out: PathBuf,
    /// Private key (PKCS#8 PEM) to sign with.
    #[arg(long)]
    pub signing_key: PathBuf,
    /// Embodiments the policy may drive (comma-separated).
    #[arg(long, default_value = "g1_gripper,g1_dexterous")]
    pub embodiments: String,
    /// Export the raw weights even where the checkpoint carries their moving average (EMA,
    /// the stage's `ema_decay`), which is exported by default.
    #[arg(long)]
    pub raw_weights: bool,
    /// Actions per chunk the policy executes before re-planning when `joyra policy eval` and
    /// `joyra robot` are not given `--replan-every` (LeRobot's `n_action_steps`; the policy's
    /// `run_settings.json`); default: 4.
    #[arg(long, value_name = "N")]
    pub n_action_steps: Option<usize>,
    /// The starting-noise scale it runs at when they are not given `--noise-scale`;
    /// default: 1.
    #[arg(long, value_name = "S")]
    pub noise_scale: Option<f32>,
    /// Gate the chunk's gripper commands by the waypoints' read-out (`on`) or not (`off`),
    /// for a policy that reads waypoints (`deploy/src/runtime/waypoint_phase.rs`); default:
    /// off.
    #[arg(long, value_name = "on|off")]
    pub gripper_gate: Option<String>,
}

/// Runs `joyra policy export`; returns the policy's digest.
pub fn run_policy_export(args: &PolicyExportArgs) -> Result<String, CliError> {
    let embodiments = args
        .embodiments
        .split(',')
        .map(|e| parse_embodiment(e.trim()))
        .collect::<Result<Vec<_>, _>>()?;
    let key = joyra_checkpoint::signing::load_signing_key(&args.signing_key)?;
    use crate::runtime::policy::{export_checkpoint_with, ExportOptions, ExportWeights};
    if args.n_action_steps == Some(0) {
        return Err(CliError::Arg {
            arg: "--n-action-steps",
            why: "must be at least 1".into(),
        });
    }
    InferenceArgs {
        noise_scale: args.noise_scale,
        ..InferenceArgs::default()
    }
    .check()?;
    let opts = ExportOptions {
        weights: if args.raw_weights {
            ExportWeights::Raw
        } else {
            ExportWeights::PreferEma
        },
        run_settings: crate::runtime::policy::RunSettings {
            n_action_steps: args.n_action_steps,
            noise_scale: args.noise_scale,
            gripper_gate: match args.gripper_gate.as_deref() {
                None | Some("off") => false,
                Some("on") => true,
                Some(other) => {
                    return Err(CliError::Arg {
                        arg: "--gripper-gate",
                        why: format!("`{other}`: expected on or off"),
                    })
                }
            },
        },
    };
    let (digest, own) =
        export_checkpoint_with(&args.checkpoint, &args.out, &embodiments, &key, &opts)?;
    if !own {
        tracing::warn!(
            checkpoint = %args.checkpoint.display(),
            "the checkpoint carries no normalisation statistics or tokenizer; exported identity statistics and plain tokenizers"
        );
    }
    println!("{} {}", args.out.display(), digest);
    Ok(digest)
}
