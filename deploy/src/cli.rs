//! The command-line face of joyra-deploy's world and data: `joyra sim render`,
//! `joyra sim contact-sheet` and `joyra data generate`. clap derive structs plus `run_*`
//! functions; the `joyra` binary only composes them.
//!
//! It must not hold logic that the library lacks: every command is a thin call into
//! [`crate::datagen`] and [`crate::sim`], so tests drive the library directly.

use std::path::PathBuf;

use clap::{Args, Subcommand};
use joyra_model::action_space::Embodiment;
use joyra_sampler::episode::Source;

use crate::datagen::common::{check_image_size, write_png};
use crate::datagen::rollout::{initial_tick, parse_setting, Setting, TASKS};
use crate::datagen::{self, DatagenError, GenerateOptions, GenerateReport};
use crate::sim::render::Renderer;

/// `joyra sim …`: look at the simulated world.
#[derive(Debug, Clone, Args)]
pub struct SimArgs {
    /// What to do.
    #[command(subcommand)]
    pub command: SimCommand,
}

/// The `joyra sim` subcommands.
#[derive(Debug, Clone, Subcommand)]
pub enum SimCommand {
    /// Render what a camera sees at the start of a task to a PNG.
    Render(RenderArgs),
    /// Tile every task × {Easy, Hard} head-camera frame into one PNG.
    ContactSheet(ContactSheetArgs),
}

/// Arguments of `joyra sim render`.
#[derive(Debug, Clone, Args)]
pub struct RenderArgs {
    /// Task: headphones, mouse, cup, croissant, food_scraps, remedy.
    #[arg(long)]
    pub task: String,
    /// easy or hard.
    #[arg(long, default_value = "easy")]
    pub setting: String,
    /// Scene seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Camera name: head, left_wrist, right_wrist.
    #[arg(long, default_value = "head")]
    pub camera: String,
    /// Image side, pixels (8..=224).
    #[arg(long, default_value_t = 64)]
    pub size: u32,
    /// Embodiment: g1_gripper, g1_dexterous, single_arm_gripper, human_hand.
    #[arg(long, default_value = "g1_gripper")]
    pub embodiment: String,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

/// Arguments of `joyra sim contact-sheet`.
#[derive(Debug, Clone, Args)]
pub struct ContactSheetArgs {
    /// Output PNG.
    #[arg(long, default_value = "docs/contact_sheet.png")]
    pub out: PathBuf,
    /// Side of each tile, pixels (8..=224).
    #[arg(long, default_value_t = 128)]
    pub size: u32,
    /// Seeds per setting (columns: Easy seeds, then Hard seeds).
    #[arg(long, default_value_t = 2)]
    pub seeds: u64,
}

/// `joyra data …`: make training data.
#[derive(Debug, Clone, Args)]
pub struct DataArgs {
    /// What to do.
    #[command(subcommand)]
    pub command: DataCommand,
}

/// The `joyra data` subcommands.
#[derive(Debug, Clone, Subcommand)]
pub enum DataCommand {
    /// Generate episodes of one source as MCAP files.
    Generate(GenerateArgs),
}

/// Arguments of `joyra data generate`.
#[derive(Debug, Clone, Args)]
pub struct GenerateArgs {
    /// web, human, sim or real.
    #[arg(long)]
    pub source: String,
    /// Comma-separated task names, or `all`.
    #[arg(long, default_value = "all")]
    pub tasks: String,
    /// Episodes per task and setting.
    #[arg(long, default_value_t = 1)]
    pub episodes: usize,
    /// Base seed (episode i uses scene seed seed + i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// easy, hard or both.
    #[arg(long, default_value = "both")]
    pub setting: String,
    /// Image side, pixels (8..=224).
    #[arg(long, default_value_t = 64)]
    pub size: u32,
    /// Also render the wrist cameras (sim and real).
    #[arg(long)]
    pub wrist_cameras: bool,
    /// Comma-separated embodiments of the sim source (g1_gripper, g1_dexterous,
    /// single_arm_gripper), or `all`.
    #[arg(long, default_value = "all")]
    pub embodiments: String,
    /// DART noise of the sim source's expert, metres (e.g. 0.02): the robot executes the
    /// command plus a slowly varying offset of this standard deviation during transport moves,
    /// while the clean command is recorded. 0 = clean demonstrations.
    #[arg(long, default_value_t = 0.0)]
    pub dart_noise: f64,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

fn is_sim_embodiment(e: Embodiment) -> bool {
    crate::datagen::sim::EMBODIMENTS.contains(&e)
}

fn parse_embodiment(name: &str) -> Result<Embodiment, DatagenError> {
    Embodiment::from_name(name).ok_or_else(|| DatagenError::BadOption {
        option: "--embodiment",
        reason: format!("unknown embodiment {name:?}; known: g1_gripper, g1_dexterous, single_arm_gripper, human_hand"),
    })
}

/// Renders one camera of a task's first tick; returns `(width, height, rgb)`.
pub fn render_frame(args: &RenderArgs) -> Result<(u32, u32, Vec<u8>), DatagenError> {
    let setting = parse_setting(&args.setting)?;
    check_image_size(args.size)?;
    let embodiment = parse_embodiment(&args.embodiment)?;
    let tick = initial_tick(
        &args.task,
        setting,
        args.seed,
        embodiment,
        args.size,
        args.camera != "head",
    )?;
    let camera = tick
        .cameras
        .iter()
        .find(|c| c.name == args.camera)
        .ok_or_else(|| DatagenError::BadOption {
            option: "--camera",
            reason: format!(
                "{} has no camera {:?}; it has: {}",
                embodiment.name(),
                args.camera,
                tick.cameras
                    .iter()
                    .map(|c| c.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })?;
    let mut rgb = Vec::new();
    Renderer::new().render_into(&tick.scene, camera, &mut rgb);
    Ok((camera.width, camera.height, rgb))
}

/// `joyra sim render`: writes the PNG and returns its path.
pub fn run_render(args: &RenderArgs) -> Result<PathBuf, DatagenError> {
    let (w, h, rgb) = render_frame(args)?;
    write_png(&args.out, w, h, &rgb)?;
    Ok(args.out.clone())
}

/// Gap between contact-sheet tiles, pixels.
const SHEET_GAP_PX: u32 = 2;

/// The contact sheet as `(width, height, rgb)`: one row per task (in [`TASKS`] order), columns
/// Easy seeds `0..seeds` then Hard seeds `0..seeds`, head camera of the G1.
pub fn contact_sheet(size: u32, seeds: u64) -> Result<(u32, u32, Vec<u8>), DatagenError> {
    check_image_size(size)?;
    if !(1..=8).contains(&seeds) {
        return Err(DatagenError::BadOption {
            option: "--seeds",
            reason: format!("{seeds} is outside 1..=8"),
        });
    }
    let cols = 2 * seeds as u32;
    let rows = TASKS.len() as u32;
    let (w, h) = (
        cols * size + (cols + 1) * SHEET_GAP_PX,
        rows * size + (rows + 1) * SHEET_GAP_PX,
    );
    let mut sheet = vec![255u8; (w * h * 3) as usize];
    let mut renderer = Renderer::new();
    let mut tile = Vec::new();
    for (r, task) in TASKS.iter().enumerate() {
        for c in 0..cols {
            let setting = if c < seeds as u32 {
                Setting::Easy
            } else {
                Setting::Hard
            };
            let seed = (c as u64) % seeds;
            let tick = initial_tick(task, setting, seed, Embodiment::G1Gripper, size, false)?;
            let Some(cam) = tick.cameras.first() else {
                continue;
            };
            renderer.render_into(&tick.scene, cam, &mut tile);
            let (x0, y0) = (
                SHEET_GAP_PX + c * (size + SHEET_GAP_PX),
                SHEET_GAP_PX + r as u32 * (size + SHEET_GAP_PX),
            );
            for y in 0..size {
                let src = (y * size * 3) as usize;
                let dst = (((y0 + y) * w + x0) * 3) as usize;
                sheet[dst..dst + (size * 3) as usize]
                    .copy_from_slice(&tile[src..src + (size * 3) as usize]);
            }
        }
    }
    Ok((w, h, sheet))
}

/// `joyra sim contact-sheet`: writes the PNG and returns its path.
pub fn run_contact_sheet(args: &ContactSheetArgs) -> Result<PathBuf, DatagenError> {
    let (w, h, rgb) = contact_sheet(args.size, args.seeds)?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| DatagenError::Output {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    write_png(&args.out, w, h, &rgb)?;
    Ok(args.out.clone())
}

/// Runs a `joyra sim` command.
pub fn run_sim(args: &SimArgs) -> Result<(), DatagenError> {
    let path = match &args.command {
        SimCommand::Render(a) => run_render(a)?,
        SimCommand::ContactSheet(a) => run_contact_sheet(a)?,
    };
    tracing::info!(path = %path.display(), "wrote");
    Ok(())
}

/// The generation options of `joyra data generate`'s arguments, validated.
pub fn generate_options(args: &GenerateArgs) -> Result<GenerateOptions, DatagenError> {
    let source = Source::from_name(&args.source).ok_or_else(|| DatagenError::UnknownSource {
        name: args.source.clone(),
    })?;
    let settings = match args.setting.as_str() {
        "both" => Setting::ALL.to_vec(),
        s => vec![parse_setting(s)?],
    };
    let tasks: Vec<String> = if args.tasks.trim() == "all" {
        Vec::new()
    } else {
        args.tasks
            .split(',')
            .map(|t| t.trim().to_string())
            .filter(|t| !t.is_empty())
            .collect()
    };
    if tasks.is_empty() && args.tasks.trim() != "all" {
        return Err(DatagenError::BadOption {
            option: "--tasks",
            reason: "no task named; use a,b or all".into(),
        });
    }
    let mut opts = GenerateOptions::new(source, args.out.clone());
    opts.tasks = tasks;
    opts.resolved_tasks()?;
    opts.episodes = args.episodes;
    opts.seed = args.seed;
    opts.settings = settings;
    opts.image_size = args.size;
    opts.wrist_cameras = args.wrist_cameras;
    if !(args.dart_noise.is_finite() && (0.0..=0.1).contains(&args.dart_noise)) {
        return Err(DatagenError::BadOption {
            option: "--dart-noise",
            reason: format!(
                "{} is not a noise level in metres between 0 and 0.1",
                args.dart_noise
            ),
        });
    }
    if args.dart_noise > 0.0 && source != Source::Sim {
        return Err(DatagenError::BadOption {
            option: "--dart-noise",
            reason: format!(
                "only the sim source's expert takes DART noise, not {}",
                source.name()
            ),
        });
    }
    opts.dart_noise_m = args.dart_noise;
    if args.embodiments.trim() != "all" {
        if source != Source::Sim {
            return Err(DatagenError::BadOption {
                option: "--embodiments",
                reason: format!(
                    "only the sim source has a choice of embodiments, not {}",
                    source.name()
                ),
            });
        }
        opts.embodiments = args
            .embodiments
            .split(',')
            .map(str::trim)
            .filter(|e| !e.is_empty())
            .map(parse_embodiment)
            .collect::<Result<_, _>>()?;
        if let Some(e) = opts.embodiments.iter().find(|e| !is_sim_embodiment(**e)) {
            return Err(DatagenError::BadOption {
                option: "--embodiments",
                reason: format!("{} is not an embodiment of the sim source", e.name()),
            });
        }
    }
    opts.progress = !args.quiet;
    Ok(opts)
}

/// Runs a `joyra data` command and prints what it wrote.
pub fn run_data(args: &DataArgs) -> Result<GenerateReport, DatagenError> {
    match &args.command {
        DataCommand::Generate(a) => {
            let report = datagen::generate(&generate_options(a)?)?;
            println!(
                "{}: {} episodes, {} frames, {} VQA pairs in {} files, {:.1} s, {:.1} episodes/min; expert failures: {}{}",
                report.source.name(),
                report.episodes,
                report.frames,
                report.vqa_pairs,
                report.files.len(),
                report.seconds,
                report.episodes_per_minute(),
                report.expert_failures.len(),
                if a.dart_noise > 0.0 {
                    " (not written: DART noise)"
                } else {
                    ""
                }
            );
            Ok(report)
        }
    }
}
