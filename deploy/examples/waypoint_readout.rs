//! The waypoints' read-out of a policy with `keyframe_waypoints` against the demonstrations'
//! labels: for each episode of an MCAP file, the policy reads the first frame and each right-arm
//! waypoint it predicts (position, rotation, closedness, hold) is printed beside the label
//! (`joyra_sampler::waypoints::episode_waypoints` of the recorded commands), with the errors'
//! RMS per slot over the episodes at the end: position in cm, rotation in rad.
//!
//! Run: `cargo run --release -p joyra-deploy --example waypoint_readout -- POLICY_DIR KEY.pub
//! FILE.mcap [--episodes 3] [--quiet]`.

use joyra_checkpoint::signing::load_verifying_key;
use joyra_deploy::runtime::policy::Policy;
use joyra_model::batch::WAYPOINTS;
use joyra_model::readouts::labels::KeyframeReadout;
use joyra_model::tokens::ImageInput;
use joyra_sampler::keyposes::KEYPOSE_SCALE_M;
use joyra_sampler::mcap_io::EpisodeFile;
use joyra_sampler::waypoints::{
    arm_holds, episode_waypoints, CLOSED_AT, HOLD_SYNC_AT, HOLD_TICKS_AT, HOLD_TICKS_UNIT,
    ROTATIONS_AT,
};
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        return Err(
            "usage: waypoint_readout POLICY_DIR KEY.pub FILE.mcap [--episodes N] [--quiet]".into(),
        );
    }
    let key = load_verifying_key(&PathBuf::from(&args[1]))?;
    let policy = Policy::load(&PathBuf::from(&args[0]), &key)?;
    let file = EpisodeFile::open(PathBuf::from(&args[2]))?;
    let episodes = args
        .iter()
        .position(|a| a == "--episodes")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(3usize);
    let quiet = args.iter().any(|a| a == "--quiet");
    // Squared errors per slot: position (cm²), rotation (rad²); closedness wrong counts.
    let mut sq = vec![(0.0f64, 0.0f64, 0usize, 0usize); WAYPOINTS];
    for ep in file.read_all()?.into_iter().take(episodes) {
        let Some(first) = ep.frames.first() else {
            continue;
        };
        let images: Vec<ImageInput<'_>> = first
            .images
            .iter()
            .map(|im| ImageInput {
                width: im.width,
                height: im.height,
                rgb: &im.rgb,
            })
            .collect();
        let Some(KeyframeReadout::Waypoints(pred)) = policy.keyframe_readout(&images)? else {
            return Err("the policy has no waypoints' read-out".into());
        };
        let pred = pred.as_tensor().to_vec();
        let actions: Vec<f32> = ep.frames.iter().flat_map(|f| f.action.clone()).collect();
        let n = ep.frames.len();
        let (label, _) = episode_waypoints(
            &actions,
            n,
            &first.state,
            &first.state,
            &ep.meta.action_mask,
        );
        let events = arm_holds(&actions, n, 1, &first.state).len();
        if !quiet {
            println!("{} ({events} right-arm waypoints)", ep.meta.episode_id);
        }
        for (k, e) in sq.iter_mut().enumerate().take(events.min(WAYPOINTS)) {
            let slot = WAYPOINTS + k;
            let p = |v: &[f32], j: usize| 100.0 * KEYPOSE_SCALE_M * v[slot * 3 + j];
            let r = |v: &[f32], j: usize| v[ROTATIONS_AT + slot * 3 + j];
            let (dp, dr): (f64, f64) = (0..3)
                .map(|j| {
                    (
                        f64::from(p(&pred, j) - p(&label, j)).powi(2),
                        f64::from(r(&pred, j) - r(&label, j)).powi(2),
                    )
                })
                .fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
            let wrong = (pred[CLOSED_AT + slot] > 0.5) != (label[CLOSED_AT + slot] > 0.5);
            *e = (e.0 + dp, e.1 + dr, e.2 + 1, e.3 + usize::from(wrong));
            if !quiet {
                println!(
                    "  {k:2}: xyz cm pred ({:6.1} {:6.1} {:6.1}) label ({:6.1} {:6.1} {:6.1}) | rot pred ({:5.2} {:5.2} {:5.2}) label ({:5.2} {:5.2} {:5.2}) | closed {:.2}/{} | hold ticks {:.0}/{:.0} waits {:.1}/{:.0}",
                    p(&pred, 0), p(&pred, 1), p(&pred, 2), p(&label, 0), p(&label, 1), p(&label, 2),
                    r(&pred, 0), r(&pred, 1), r(&pred, 2), r(&label, 0), r(&label, 1), r(&label, 2),
                    pred[CLOSED_AT + slot], label[CLOSED_AT + slot],
                    pred[HOLD_TICKS_AT + slot] * HOLD_TICKS_UNIT, label[HOLD_TICKS_AT + slot] * HOLD_TICKS_UNIT,
                    pred[HOLD_SYNC_AT + slot], label[HOLD_SYNC_AT + slot]
                );
            }
        }
    }
    println!("slot  n  position RMS (cm)  rotation RMS (rad)  closedness wrong");
    for (k, (dp, dr, c, w)) in sq.iter().enumerate().filter(|(_, e)| e.2 > 0) {
        let c = *c as f64;
        println!(
            "{k:4} {c:3}  {:17.2}  {:18.3}  {w}",
            (dp / c).sqrt(),
            (dr / c).sqrt()
        );
    }
    Ok(())
}
