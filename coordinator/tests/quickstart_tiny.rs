//! The tiny quickstart (README's main command, `joyra quickstart --tiny`) end to end, as CI
//! runs it: data of all four sources, stages 1 → 2 → 3 through local mode, evaluation on the
//! sim G1, gated promotion to a robot runtime on zenoh, the summary and its files.

use joyra_coordinator::quickstart::{run, QuickstartArgs};

#[test]
fn the_tiny_quickstart_passes_end_to_end() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let port = 21000 + (std::process::id() % 2000) as u16;
    let args = QuickstartArgs {
        tiny: true,
        out: tmp.path().join("qs"),
        seed: 1,
        robot_endpoint: format!("tcp/127.0.0.1:{port}"),
    };
    let s = run(&args).expect("quickstart");
    assert_eq!(s.episodes.len(), 4, "all four sources");
    assert!(s.episodes.iter().all(|(_, n)| *n > 0), "{:?}", s.episodes);
    let ck = s
        .final_checkpoint
        .as_ref()
        .expect("training committed a final checkpoint");
    assert!(ck.to_string_lossy().contains("stage3"), "{}", ck.display());
    assert!(
        s.trained,
        "the evaluated policy holds the trained weights: {}",
        s.note
    );
    for p in &s.report {
        assert!(p.exists(), "{}", p.display());
    }
    assert!(s.recordings.join("rollouts-mouse.mcap").exists());
    // The gate is a real one: promoted only if it beats the untrained policy on the
    // validation seeds; a few training steps of the tiny model may not.
    assert!(
        s.promoted == (s.val_success > s.val_untrained_success),
        "gate: {}",
        s.gate_reason
    );
    assert_eq!(
        s.robot_swaps,
        u64::from(s.promoted),
        "the robot took what passed"
    );
    assert!(args.out.join("summary.json").exists());
    assert!(args
        .out
        .join("promotions/g1-local.decisions.jsonl")
        .exists());
}
