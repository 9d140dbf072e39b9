//! Open-loop check of a policy against recorded demonstrations (LeRobot's and openpi's
//! "replay the data set through the policy" check): for every `--every`th frame of each episode
//! in an MCAP file, the policy sees the recorded cameras, state and instruction, and its chunk's
//! first `--rows` actions are compared with the recorded ones. Prints the median and 90th
//! percentile error of the right arm's xyz (cm) and gripper per episode and overall, and the
//! median by chunk step (a well-fitted policy's error grows along the chunk). A policy
//! that is far off here cannot work closed-loop; one that is close here but fails closed-loop
//! is compounding its errors.
//!
//! Run: `cargo run --release -p joyra-deploy --example openloop -- POLICY_DIR KEY.pub FILE.mcap`
//! `[--every 8] [--rows 8] [--episodes 3] [--noise-scale 1] [--trace]`; `--trace` prints every
//! window's right-hand motion (xyz, cm), the expert's against the policy's; `--blind` shows
//! the policy mid-grey images (a policy that ignores its cameras scores the same).
//! A policy trained with the keypose head (`ModelConfig::keypose_weight`) also gets its head's
//! error against the demonstration's next keypose (`sampler::keyposes::next_keyposes`), RMS per
//! coordinate in cm, at each episode's first frame (where only the cameras can tell where the
//! object is) and over every compared frame.

use joyra_checkpoint::signing::load_verifying_key;
use joyra_deploy::runtime::policy::{Policy, PolicyObservation};
use joyra_model::action_space::ACTION_DIM;
use joyra_model::tokens::ImageInput;
use joyra_sampler::keyposes::{next_keyposes, KEYPOSE_SCALE_M};
use joyra_sampler::mcap_io::EpisodeFile;
use std::path::PathBuf;

fn flag(args: &[String], name: &str, default: usize) -> usize {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn pct(v: &mut [f32], q: f64) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    v.sort_by(f32::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        return Err(
            "usage: openloop POLICY_DIR KEY.pub FILE.mcap [--every N] [--rows N] [--episodes N] [--noise-scale X] [--trace] [--blind]"
                .into(),
        );
    }
    let key = load_verifying_key(&PathBuf::from(&args[1]))?;
    let mut policy = Policy::load(&PathBuf::from(&args[0]), &key)?;
    if let Some(i) = args.iter().position(|a| a == "--noise-scale") {
        let v = args.get(i + 1).ok_or("--noise-scale needs a value")?;
        let s: f32 = v.parse().map_err(|e| format!("--noise-scale {v:?}: {e}"))?;
        policy.set_noise_scale(s)?;
    }
    let file = EpisodeFile::open(PathBuf::from(&args[2]))?;
    let (every, rows, episodes) = (
        flag(&args, "--every", 8).max(1),
        flag(&args, "--rows", 8).max(1),
        flag(&args, "--episodes", 3),
    );
    let trace = args.iter().any(|a| a == "--trace");
    let blind = args.iter().any(|a| a == "--blind");
    let (mut all_xyz, mut all_grip) = (Vec::new(), Vec::new());
    // Right-arm xyz error by chunk step k, over every episode.
    let mut by_step: Vec<Vec<f32>> = vec![Vec::new(); rows];
    // Per window: the policy's displacement of the right hand over the compared steps over
    // the expert's (1: as far; < 1: a chunk that moves too little).
    let mut reach: Vec<f32> = Vec::new();
    // The keypose head's squared errors (cm²) per labelled coordinate, per arm (left,
    // right): at first frames, and at every compared frame.
    let (mut kp_first, mut kp_all) = ([Vec::new(), Vec::new()], [Vec::new(), Vec::new()]);
    for ep in file.read_all()?.into_iter().take(episodes) {
        let (mut xyz, mut grip) = (Vec::new(), Vec::new());
        // Every frame's state, for a policy that sees past states (`history`).
        let states: Vec<[f32; ACTION_DIM]> = ep
            .frames
            .iter()
            .map(|f| {
                let mut s = [0.0f32; ACTION_DIM];
                s.copy_from_slice(&f.state);
                s
            })
            .collect();
        for (t, frame) in ep.frames.iter().enumerate().step_by(every) {
            // `--blind`: every camera shows mid-grey, to see how much the chunk depends on
            // what the policy sees.
            let grey: Vec<Vec<u8>> = frame
                .images
                .iter()
                .map(|im| vec![128; im.rgb.len()])
                .collect();
            let images: Vec<ImageInput<'_>> = frame
                .images
                .iter()
                .zip(&grey)
                .map(|(im, g)| ImageInput {
                    width: im.width,
                    height: im.height,
                    rgb: if blind { g } else { &im.rgb },
                })
                .collect();
            let mut state = [0.0f32; ACTION_DIM];
            state.copy_from_slice(&frame.state);
            let obs = PolicyObservation {
                images: &images,
                state: &state,
                history: &states[..t],
                instruction: &ep.meta.instruction,
                first_images: None,
                gripper_toggles: [0, 0],
                gripper_closed: [false, false],
                waypoint_phase: Default::default(),
                oracle_keypose: None,
            };
            let out = policy.plan(&obs, ep.meta.embodiment, t as u64)?;
            if let Some(pred) = out.keypose {
                let actions: Vec<f32> = ep.frames.iter().flat_map(|f| f.action.clone()).collect();
                let (label, mask) = next_keyposes(
                    &actions,
                    ep.frames.len(),
                    t,
                    &frame.state,
                    &ep.meta.action_mask,
                );
                for arm in 0..2 {
                    for j in 0..3 {
                        if mask[3 * arm + j] > 0.0 {
                            let at = [0, 6][arm] + j;
                            let want = frame.state[at] + KEYPOSE_SCALE_M * label[3 * arm + j];
                            let e2 = (100.0 * (pred[arm][j] - want)).powi(2);
                            kp_all[arm].push(e2);
                            if t == 0 {
                                kp_first[arm].push(e2);
                            }
                        }
                    }
                }
            }
            // How far the chunk's last compared action moves the hand from the frame's state,
            // against how far the recorded one does (windows where the expert moves ≥ 2 cm).
            let last = rows.min(out.actions.len()).saturating_sub(1);
            if let (Some(a), Some(rec)) = (out.actions.get(last), ep.frames.get(t + last)) {
                let dist = |x: &[f32]| -> f32 {
                    (6..9)
                        .map(|i| (x[i] - frame.state[i]).powi(2))
                        .sum::<f32>()
                        .sqrt()
                };
                let expert = dist(&rec.action);
                if expert >= 0.02 {
                    reach.push(dist(a) / expert);
                }
                if trace {
                    let d = |x: &[f32]| -> String {
                        (6..9)
                            .map(|i| format!("{:+6.1}", 100.0 * (x[i] - frame.state[i])))
                            .collect::<Vec<_>>()
                            .join(" ")
                    };
                    println!(
                        "  {} t {t:4}: hand motion by step {last}, cm: expert {} | policy {}",
                        ep.meta.episode_id,
                        d(&rec.action),
                        d(a)
                    );
                }
            }
            for (k, a) in out.actions.iter().take(rows).enumerate() {
                let Some(rec) = ep.frames.get(t + k) else {
                    break;
                };
                let d: f32 = (6..9).map(|i| (a[i] - rec.action[i]).powi(2)).sum();
                xyz.push(100.0 * d.sqrt());
                by_step[k].push(100.0 * d.sqrt());
                grip.push((a[13] - rec.action[13]).abs());
            }
        }
        println!(
            "{}: {} frames | right xyz error cm median {:.2} p90 {:.2} | gripper median {:.3} p90 {:.3}",
            ep.meta.episode_id,
            ep.frames.len(),
            pct(&mut xyz.clone(), 0.5),
            pct(&mut xyz.clone(), 0.9),
            pct(&mut grip.clone(), 0.5),
            pct(&mut grip.clone(), 0.9),
        );
        all_xyz.extend(xyz);
        all_grip.extend(grip);
    }
    println!(
        "all: right xyz error cm median {:.2} p90 {:.2} | gripper median {:.3} p90 {:.3}",
        pct(&mut all_xyz.clone(), 0.5),
        pct(&mut all_xyz.clone(), 0.9),
        pct(&mut all_grip.clone(), 0.5),
        pct(&mut all_grip.clone(), 0.9)
    );
    let steps: Vec<String> = by_step
        .iter_mut()
        .enumerate()
        .map(|(k, v)| format!("k{k} {:.2}", pct(v, 0.5)))
        .collect();
    println!(
        "right xyz error cm median by chunk step: {}",
        steps.join(" | ")
    );
    if kp_all.iter().any(|v| !v.is_empty()) {
        let rms = |v: &[f32]| (v.iter().sum::<f32>() / v.len().max(1) as f32).sqrt();
        for (arm, name) in ["left", "right"].iter().enumerate() {
            println!(
                "keypose head, {name} arm, RMS per coordinate, cm: first frames {:.2} (n {}) | every compared frame {:.2} (n {})",
                rms(&kp_first[arm]),
                kp_first[arm].len(),
                rms(&kp_all[arm]),
                kp_all[arm].len()
            );
        }
    }
    let n = reach.len();
    println!(
        "right hand displacement by step {}, policy / expert (windows moving >= 2 cm, n {n}): median {:.2} p10 {:.2} p90 {:.2}",
        rows - 1,
        pct(&mut reach.clone(), 0.5),
        pct(&mut reach.clone(), 0.1),
        pct(&mut reach, 0.9)
    );
    Ok(())
}
