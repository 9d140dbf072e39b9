//! kill −9 of a `joyra worker` training the real VLA model (the worker's `ModelRunner`, not
//! the synthetic loop), through a `joyra coordinator` on zenoh over loopback TCP: the loss is
//! seen, the group re-forms (W = 2 → 1, then a replacement), training resumes from the last
//! checkpoint, and the final stage-3 model tensors equal an uninterrupted `joyra train
//! --local` run of the same spec bit for bit.
//!
//! It must not use the synthetic runner, and must not compare within a tolerance: the fixed
//! reduction tree over fixed micro-batches makes the resumed run bit-identical.

mod common;

use std::time::{Duration, Instant};

use common::{final_checkpoint, job_checkpoints, model_bits, model_spec_text, train_local, World};
use joyra_checkpoint::Store;
use joyra_wire::JobState;

/// Steps per stage; checkpoints every 2 steps.
const STEPS: u64 = 6;

#[test]
fn a_model_worker_killed_mid_stage_resumes_bit_identically() {
    let mut w = World::new("modelfault");
    let data = w.path().join("data");
    let episodes = joyra_deploy::quickstart::generate_data(&data, true, 11).expect("data");
    assert!(episodes.iter().all(|(_, n)| *n > 0), "{episodes:?}");
    let spec = model_spec_text(&data, STEPS);

    // (a) The reference: the same spec, uninterrupted, in local mode (W = 1).
    let reference = w.path().join("reference");
    std::fs::create_dir_all(&reference).expect("dir");
    std::fs::write(reference.join("job.toml"), &spec).expect("write spec");
    train_local("model", &reference.join("job.toml"));
    let want = model_bits(&final_checkpoint(&reference.join("run")));
    assert!(!want.is_empty(), "the reference holds model tensors");
    // Stage 3 trained: its weights moved from stage 2's final ones, so equality below is news.
    let ref_job = job_checkpoints(&reference.join("run")).expect("reference checkpoints");
    let stage2 = ref_job.join("stage2").join(format!("s2-{STEPS:06}"));
    let before = model_bits(&stage2);
    let moved: usize = before
        .iter()
        .zip(&want)
        .map(|(b, w)| b.2.iter().zip(&w.2).filter(|(x, y)| x != y).count())
        .sum();
    assert!(
        moved > 0,
        "stage 3 changed no weight of {}",
        stage2.display()
    );

    // (b) Coordinator and two model workers on zenoh; kill −9 of rank 0 in stage 2.
    let cluster = w.path().join("cluster");
    std::fs::create_dir_all(&cluster).expect("dir");
    let spec_path = cluster.join("job.toml");
    std::fs::write(&spec_path, &spec).expect("write spec");
    w.coordinator();
    w.model_worker("w0");
    w.model_worker("w1");
    let job = w.submit(&spec_path);

    // Wait (on the file system: the model's steps are quick) for stage 2's checkpoint past
    // step 2, committed while both workers trained.
    let run = cluster.join("run");
    let start = Instant::now();
    let mid = loop {
        let hit = job_checkpoints(&run).and_then(|j| {
            let s = Store::open(j.join("stage2")).ok()?;
            let (id, _) = s.latest_valid().ok()??;
            let step: u64 = id.as_str().strip_prefix("s2-")?.parse().ok()?;
            (step > 2).then_some((id.as_str().to_string(), step))
        });
        if let Some(h) = hit {
            break h;
        }
        if start.elapsed() > Duration::from_secs(60) {
            w.dump_logs();
            panic!("no stage-2 checkpoint past step 2 within 60 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    // Rank 0 (the checkpoint writer; ranks order by host, then id) goes; a replacement
    // joins, so the group goes 2 → 1 and back to 2 (or straight to the new pair).
    w.kill("w0");
    let killed_at = Instant::now();
    w.model_worker("w2");

    let s = w.wait_for(
        &job,
        "the job's end, within 90 s of the kill",
        Duration::from_secs(90),
        |s| s.state.is_terminal(),
    );
    if s.state != JobState::Succeeded {
        w.dump_logs();
        panic!("the job ended {s:?}");
    }
    let logs = w.logs(&job);
    assert!(
        logs.contains("re-forming after worker w0 lost"),
        "the loss is seen (killed at {mid:?}, {:?} ago):\n{logs}",
        killed_at.elapsed()
    );
    assert!(
        logs.contains("ranks [\"w0\", \"w1\"]"),
        "w0 was rank 0 when it was killed:\n{logs}"
    );
    assert_eq!(s.stage, 3, "{s:?}");
    let ck = s.last_checkpoint.clone().expect("a final checkpoint");
    assert!(ck.to_string_lossy().contains("stage3"), "{}", ck.display());
    let got = model_bits(&ck);
    eprintln!(
        "killed w0 after {mid:?}; final {} (generation {}); {} tensors, {} values; \
         stage 3 moved {moved} of them",
        ck.display(),
        s.generation,
        got.len(),
        got.iter().map(|t| t.2.len()).sum::<usize>()
    );
    eprintln!("{logs}");
    assert_eq!(got.len(), want.len(), "tensor count");
    for (g, r) in got.iter().zip(&want) {
        assert_eq!((&g.0, &g.1), (&r.0, &r.1), "tensor name and shape");
        let diff = g.2.iter().zip(&r.2).filter(|(a, b)| a != b).count();
        assert_eq!(
            diff,
            0,
            "tensor {} differs from the reference in {diff} of {} values (killed at {mid:?})",
            g.0,
            g.2.len()
        );
    }
}
