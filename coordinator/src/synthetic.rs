//! A synthetic [`StageRunner`]: trains a seeded linear-regression objective instead of the
//! VLA model, with everything else real — the mixture's per-source counts enforced with the
//! rounding carried forward, the global batch fixed by (seed, stage, step), the learning-rate
//! schedule, weight decay and clipping, checkpoints committed atomically (temporary name,
//! fsync, rename) with the sampler state, retention, resume. `joyra worker --synthetic` runs
//! it, so a cluster's control plane (zenoh, membership, journal, re-forming, stage hand-off)
//! can be rehearsed and tested without the model; its results are bit-reproducible.
//!
//! It must not pretend to be the model: its checkpoints are `synthetic.json` + `params.bin`,
//! which the checkpoint crate's loader refuses.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use joyra_wire::{EventKind, RunError, RunStage, StageRunner, StepMetrics};
use serde::{Deserialize, Serialize};

/// The parameter count of the synthetic model.
pub const DIM: usize = 32;

/// The manifest of a synthetic checkpoint (`synthetic.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SyntheticManifest {
    /// The job.
    pub job: String,
    /// The stage.
    pub stage: u8,
    /// Steps of the stage done.
    pub step: u64,
    /// Whether it is the stage's final checkpoint.
    pub is_final: bool,
    /// The world size that wrote it.
    pub world_size: u32,
    /// The sampler state: samples consumed per source in this stage.
    pub samples_actual: BTreeMap<String, u64>,
    /// The sampler state: cumulative targets per source in this stage.
    pub samples_target: BTreeMap<String, f64>,
    /// The loss at the last step.
    pub loss: f64,
}

/// The synthetic runner.
#[derive(Debug, Clone, Default)]
pub struct SyntheticRunner {
    /// Sleep this long in every step (so that tests and rehearsals can act mid-stage).
    pub step_delay: Duration,
}

/// splitmix64: a deterministic hash from (seed, …) to 64 bits.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn unit(h: u64) -> f32 {
    ((h >> 40) as f32) / ((1u64 << 24) as f32) * 2.0 - 1.0
}

/// Sample `index` of source `source` in stage `stage`: features `a` and target `y` of a fixed
/// linear teacher plus noise.
fn sample(seed: u64, stage: u8, source: usize, index: u64) -> ([f32; DIM], f32) {
    let base = mix(seed ^ mix(u64::from(stage) << 48 ^ (source as u64) << 40 ^ index));
    let mut a = [0f32; DIM];
    let mut y = 0f32;
    for (d, ad) in a.iter_mut().enumerate() {
        *ad = unit(mix(base ^ d as u64));
        let teacher = unit(mix(seed ^ 0xA5A5 ^ (d as u64) << 8 ^ source as u64));
        y += *ad * teacher;
    }
    y += 0.01 * unit(mix(base ^ 0xFFFF));
    (a, y)
}

fn initial_params(seed: u64) -> Vec<f32> {
    (0..DIM)
        .map(|d| 0.1 * unit(mix(seed ^ 0x1717 ^ d as u64)))
        .collect()
}

fn stop_requested(stop: &AtomicBool) -> Result<(), RunError> {
    if stop.load(Ordering::Relaxed) {
        Err(RunError::Stopped)
    } else {
        Ok(())
    }
}

/// Reads a synthetic checkpoint: its manifest and parameters.
pub fn read_checkpoint(dir: &Path) -> Result<(SyntheticManifest, Vec<f32>), String> {
    let m = std::fs::read(dir.join("synthetic.json"))
        .map_err(|e| format!("{}: {e}", dir.join("synthetic.json").display()))?;
    let manifest: SyntheticManifest = serde_json::from_slice(&m)
        .map_err(|e| format!("{}: {e}", dir.join("synthetic.json").display()))?;
    let p = std::fs::read(dir.join("params.bin"))
        .map_err(|e| format!("{}: {e}", dir.join("params.bin").display()))?;
    if p.len() != DIM * 4 {
        return Err(format!(
            "{}: {} bytes, expected {}",
            dir.join("params.bin").display(),
            p.len(),
            DIM * 4
        ));
    }
    let params = p
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((manifest, params))
}

fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut f = std::fs::File::create(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// Commits a checkpoint atomically: written under a temporary name, fsynced, renamed.
fn commit(dir: &Path, manifest: &SyntheticManifest, params: &[f32]) -> Result<(), String> {
    let parent = dir
        .parent()
        .ok_or_else(|| format!("{}: no parent directory", dir.display()))?;
    std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = parent.join(format!(".tmp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let io = |e: std::io::Error| format!("{}: {e}", tmp.display());
    std::fs::create_dir_all(&tmp).map_err(io)?;
    let bytes: Vec<u8> = params.iter().flat_map(|p| p.to_le_bytes()).collect();
    write_synced(&tmp.join("params.bin"), &bytes).map_err(io)?;
    let m = serde_json::to_vec_pretty(manifest).map_err(|e| e.to_string())?;
    write_synced(&tmp.join("synthetic.json"), &m).map_err(io)?;
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    std::fs::rename(&tmp, dir)
        .map_err(|e| format!("{} → {}: {e}", tmp.display(), dir.display()))?;
    if let Ok(d) = std::fs::File::open(parent) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Removes the stage's non-final checkpoints beyond the last `keep_last`.
fn retain(stage_dir: &Path, stage: u8, keep_last: u32) {
    let prefix = format!("s{stage}-step");
    let mut steps: Vec<PathBuf> = std::fs::read_dir(stage_dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .map(|n| n.to_string_lossy().starts_with(&prefix))
                .unwrap_or(false)
        })
        .collect();
    steps.sort();
    let keep = keep_last.max(1) as usize;
    if steps.len() > keep {
        for p in &steps[..steps.len() - keep] {
            let _ = std::fs::remove_dir_all(p);
        }
    }
}

/// The samples each source gives to global batch `step`: its cumulative target advanced by
/// this step's share of the batch, with the rounding carried forward (the largest remainders
/// get the leftover samples), so every source stays within one sample of its target. The
/// same float operations in the same order on every call: replaying steps 0..k reproduces
/// the state at k bit for bit, so resuming needs only the step.
fn apportion(
    plan: &joyra_wire::StagePlan,
    step: u64,
    target: &mut [f64],
    actual: &[u64],
) -> Vec<u64> {
    let n = plan.mixture.len();
    let batch = u64::from(plan.global_batch);
    let weights: Vec<f64> = plan.mixture.iter().map(|m| m.weight_at(step)).collect();
    let total: f64 = weights.iter().sum();
    let mut counts = vec![0u64; n];
    for i in 0..n {
        target[i] += batch as f64 * weights[i] / total;
        counts[i] = (target[i].floor() as u64).saturating_sub(actual[i]);
    }
    let mut left = batch.saturating_sub(counts.iter().sum());
    while left > 0 {
        let i = (0..n)
            .max_by(|&a, &b| {
                let ra = target[a] - (actual[a] + counts[a]) as f64;
                let rb = target[b] - (actual[b] + counts[b]) as f64;
                ra.total_cmp(&rb).then(b.cmp(&a))
            })
            .unwrap_or(0);
        counts[i] += 1;
        left -= 1;
    }
    counts
}

/// The newest readable checkpoint of `stage` under `stage_dir` (the final one first), if any.
fn newest_checkpoint(stage_dir: &Path, stage: u8) -> Option<(PathBuf, SyntheticManifest)> {
    let final_dir = stage_dir.join(format!("s{stage}-final"));
    if let Ok((m, _)) = read_checkpoint(&final_dir) {
        return Some((final_dir, m));
    }
    let prefix = format!("s{stage}-step");
    let mut steps: Vec<PathBuf> = std::fs::read_dir(stage_dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .map(|n| n.to_string_lossy().starts_with(&prefix))
                .unwrap_or(false)
        })
        .collect();
    steps.sort();
    steps
        .into_iter()
        .rev()
        .find_map(|p| read_checkpoint(&p).ok().map(|(m, _)| (p, m)))
}

impl StageRunner for SyntheticRunner {
    fn run_stage(
        &mut self,
        order: &RunStage,
        stop: &AtomicBool,
        report: &mut dyn FnMut(EventKind),
    ) -> Result<PathBuf, RunError> {
        let plan = &order.plan;
        let names: Vec<String> = plan.mixture.iter().map(|m| m.source.clone()).collect();
        let mut params = initial_params(plan.seed);
        let mut actual: Vec<u64> = vec![0; names.len()];
        let mut target: Vec<f64> = vec![0.0; names.len()];
        let mut start_step = 0;
        let ck_dir = plan
            .checkpoint
            .dir
            .join(order.job.to_string())
            .join(format!("stage{}", plan.stage));
        // The coordinator's resume point, or a newer checkpoint of this stage it has not
        // heard of (it may have been down while this stage went on).
        let mut from = order.resume_from.clone();
        let known_step = match &from {
            Some(p) => match read_checkpoint(p) {
                Ok((m, _)) if m.stage == plan.stage => m.step,
                Ok(_) => 0,
                Err(e) => {
                    tracing::warn!(error = %e, "the ordered resume point is unreadable");
                    0
                }
            },
            None => 0,
        };
        // Checkpoints under <dir>/<job>/stage<S> all descend from this stage's one start.
        if let Some((newer, m)) = newest_checkpoint(&ck_dir, plan.stage) {
            if m.step >= known_step && m.job == order.job.0 {
                from = Some(newer);
            }
        }
        if let Some(from) = &from {
            let (m, p) = read_checkpoint(from).map_err(RunError::Fatal)?;
            params = p;
            if m.stage == plan.stage {
                start_step = m.step;
                // The sampler's state is a function of the step: replay the apportionment.
                for step in 0..start_step {
                    let c = apportion(plan, step, &mut target, &actual);
                    actual.iter_mut().zip(c).for_each(|(a, c)| *a += c);
                }
                for (i, n) in names.iter().enumerate() {
                    if m.samples_actual.get(n).copied().unwrap_or(0) != actual[i] {
                        return Err(RunError::Fatal(format!(
                            "{}: source {n} consumed {:?} samples by step {start_step}, the replay gives {}",
                            from.display(),
                            m.samples_actual.get(n),
                            actual[i]
                        )));
                    }
                }
            }
        }
        report(EventKind::Started {
            stage: plan.stage,
            start_step,
        });
        let batch = u64::from(plan.global_batch);
        let mut loss = 0.0f64;
        for step in start_step..plan.steps {
            stop_requested(stop)?;
            let t0 = Instant::now();
            let counts = apportion(plan, step, &mut target, &actual);
            // Gradient of ½(x·a − y)² summed in a fixed order, then the mean.
            let mut grad = vec![0f32; DIM];
            let mut loss_sum = 0f64;
            for (i, &c) in counts.iter().enumerate() {
                for k in 0..c {
                    let (a, y) = sample(plan.seed, plan.stage, i, actual[i] + k);
                    let pred: f32 = a.iter().zip(&params).map(|(a, p)| a * p).sum();
                    let r = pred - y;
                    loss_sum += 0.5 * f64::from(r) * f64::from(r);
                    for d in 0..DIM {
                        grad[d] += r * a[d];
                    }
                }
                actual[i] += c;
            }
            let inv = 1.0 / batch as f32;
            grad.iter_mut().for_each(|g| *g *= inv);
            let grad_norm = grad
                .iter()
                .map(|g| f64::from(*g).powi(2))
                .sum::<f64>()
                .sqrt();
            let scale = if plan.clip_grad_norm > 0.0 && grad_norm > plan.clip_grad_norm {
                (plan.clip_grad_norm / grad_norm) as f32
            } else {
                1.0
            };
            let lr = plan.lr.at(step, plan.steps);
            let (lr32, wd32) = (lr as f32, plan.weight_decay as f32);
            for (p, g) in params.iter_mut().zip(&grad) {
                *p -= lr32 * (g * scale + wd32 * *p);
            }
            loss = loss_sum / batch as f64;
            if !self.step_delay.is_zero() {
                std::thread::sleep(self.step_delay);
            }
            let secs = t0.elapsed().as_secs_f64().max(1e-9);
            let samples_actual: BTreeMap<String, u64> =
                names.iter().cloned().zip(actual.iter().copied()).collect();
            let samples_target: BTreeMap<String, f64> =
                names.iter().cloned().zip(target.iter().copied()).collect();
            if order.rank == 0 {
                report(EventKind::Step(StepMetrics {
                    stage: plan.stage,
                    step,
                    losses: BTreeMap::from([("total".to_string(), loss)]),
                    samples_actual: samples_actual.clone(),
                    samples_target: samples_target.clone(),
                    grad_norm,
                    lr,
                    samples_per_sec: batch as f64 / secs,
                    comm_fraction: 0.0,
                    world_size: order.world_size(),
                    rank_busy_ms: Vec::new(),
                    rank_delay_ms: Vec::new(),
                }));
            }
            let done = step + 1;
            if order.rank == 0 && done % plan.checkpoint.every_steps == 0 && done < plan.steps {
                let dir = ck_dir.join(format!("s{}-step{done:08}", plan.stage));
                let m = SyntheticManifest {
                    job: order.job.to_string(),
                    stage: plan.stage,
                    step: done,
                    is_final: false,
                    world_size: order.world_size(),
                    samples_actual,
                    samples_target,
                    loss,
                };
                commit(&dir, &m, &params).map_err(RunError::Fatal)?;
                retain(&ck_dir, plan.stage, plan.checkpoint.keep_last);
                report(EventKind::Checkpoint {
                    stage: plan.stage,
                    step: done,
                    path: dir,
                });
            }
        }
        let final_dir = ck_dir.join(format!("s{}-final", plan.stage));
        if order.rank == 0 {
            let m = SyntheticManifest {
                job: order.job.to_string(),
                stage: plan.stage,
                step: plan.steps,
                is_final: true,
                world_size: order.world_size(),
                samples_actual: names.iter().cloned().zip(actual.iter().copied()).collect(),
                samples_target: names.iter().cloned().zip(target.iter().copied()).collect(),
                loss,
            };
            commit(&final_dir, &m, &params).map_err(RunError::Fatal)?;
        }
        Ok(final_dir)
    }
}
