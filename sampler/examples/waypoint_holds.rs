//! The waypoints and holds of the first episodes of an MCAP file, both arms: each waypoint's
//! frame, the last frame of its hold and the hold as the label writes it (ticks, or the other
//! arm's waypoints it waits for). A check that a task's sequence is the same in every episode
//! (a first-frame read-out learns it slot by slot).
//!
//! Run: `cargo run --release -p joyra-sampler --example waypoint_holds -- FILE.mcap [N]`.

use joyra_sampler::mcap_io::EpisodeFile;
use joyra_sampler::waypoints::{arm_holds, hold_values, HOLD_TICKS_UNIT};
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(path) = args.first() else {
        return Err("usage: waypoint_holds FILE.mcap [EPISODES]".into());
    };
    let n: usize = args.get(1).and_then(|v| v.parse().ok()).unwrap_or(3);
    let file = EpisodeFile::open(PathBuf::from(path))?;
    for ep in file.read_all()?.into_iter().take(n) {
        let Some(first) = ep.frames.first() else {
            continue;
        };
        let actions: Vec<f32> = ep.frames.iter().flat_map(|f| f.action.clone()).collect();
        let frames = ep.frames.len();
        let holds: Vec<_> = (0..2)
            .map(|arm| arm_holds(&actions, frames, arm, &first.state))
            .collect();
        println!("{} ({frames} frames)", ep.meta.episode_id);
        for (arm, name) in ["left", "right"].iter().enumerate() {
            let line: Vec<String> = (0..holds[arm].len())
                .map(|k| {
                    let w = holds[arm][k];
                    // A hold before the waypoint's toggle is negative, and runs since..frame.
                    let (t, s) = hold_values(&holds[arm], &holds[1 - arm], k);
                    let (from, to) = if t < 0.0 || s < 0.0 {
                        (w.since, w.frame)
                    } else {
                        (w.frame, w.end)
                    };
                    let when = if from < w.frame {
                        " before the toggle"
                    } else {
                        ""
                    };
                    match (t.abs(), s.abs()) {
                        (_, s) if s > 0.0 => format!("{from}-{to}(waits {s}{when})"),
                        (t, _) if t > 0.0 => {
                            format!("{from}-{to}({:.0} ticks{when})", t * HOLD_TICKS_UNIT)
                        }
                        _ => format!("{}", w.frame),
                    }
                })
                .collect();
            println!("  {name:5} {}: {}", line.len(), line.join(" "));
        }
    }
    Ok(())
}
