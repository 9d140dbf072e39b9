//! Crash safety of commit: a child process (this test binary re-executed with
//! `JOYRA_CKPT_CRASH_CHILD` set) commits checkpoints in a loop; the parent SIGKILLs it at random
//! moments, at least 50 times, and after every kill checks that every visible checkpoint
//! verifies and holds exactly the values of its step (never a partial one), that no step is
//! missing, and that `LATEST` names a valid checkpoint.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use joyra_checkpoint::{ManifestFields, Store, TensorRef};
use rand::Rng;

const CHILD_ENV: &str = "JOYRA_CKPT_CRASH_CHILD";
/// The line the child prints once it is committing (so that kills land in the commit loop).
const READY: &str = "JOYRA-CRASH-CHILD-READY";
/// Values per tensor: big enough (≈ 1.5 MB per checkpoint) that a kill often lands mid-write.
const N: usize = 128 * 1024;

fn tensor(step: u64, which: u64) -> Vec<f32> {
    (0..N)
        .map(|i| (step * 1000 + which) as f32 + i as f32 * 1e-3)
        .collect()
}

fn id(step: u64) -> String {
    format!("s1-{step:06}")
}

/// The child: continue from the newest valid checkpoint and commit forever.
#[test]
fn crash_child() {
    let Ok(dir) = std::env::var(CHILD_ENV) else {
        return;
    };
    let store = Store::open(&dir).expect("child opens the store");
    let mut step = store
        .latest_valid()
        .expect("child reads the store")
        .map(|(_, l)| l.manifest().step)
        .unwrap_or(0);
    println!("{READY}");
    loop {
        step += 1;
        let (a, b, m) = (tensor(step, 0), tensor(step, 1), tensor(step, 2));
        let model = [
            TensorRef {
                name: "layers.0.w",
                shape: &[N / 64, 64],
                data: &a,
            },
            TensorRef {
                name: "layers.1.w",
                shape: &[N],
                data: &b,
            },
        ];
        let optim = [TensorRef {
            name: "adamw.m.layers.0.w",
            shape: &[N],
            data: &m,
        }];
        let fields = ManifestFields {
            job: "crash".into(),
            stage: 1,
            step,
            parent: (step > 1).then(|| id(step - 1)),
            ..Default::default()
        };
        store
            .commit(
                &id(step),
                &model,
                &optim,
                &fields,
                &[("sampler.json", step.to_string().as_bytes())],
            )
            .expect("child commit");
    }
}

#[test]
fn sigkill_during_commit_never_leaves_a_partial_checkpoint() {
    let exe = std::env::current_exe().expect("test binary path");
    let t = tempfile::tempdir().expect("temp dir");
    let store = Store::open(t.path()).expect("open store");
    let mut rng = rand::thread_rng();
    let mut highest_seen = 0u64;
    let kills = 60;
    let mut killed_mid_commit = 0usize;
    for round in 0..kills {
        let mut child = Command::new(&exe)
            .args(["--exact", "crash_child", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, t.path())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn child");
        let stdout = child.stdout.take().expect("child stdout is piped");
        let mut lines = BufReader::new(stdout).lines();
        let ready = lines.any(|l| l.map(|l| l.contains(READY)).unwrap_or(false));
        assert!(ready, "round {round}: the child exited before it was ready");
        std::thread::sleep(Duration::from_micros(rng.gen_range(0..40_000)));
        child.kill().expect("SIGKILL the child");
        let status = child.wait().expect("reap child");
        assert!(
            !status.success(),
            "round {round}: the child must die by the signal"
        );

        let mid_commit = std::fs::read_dir(t.path())
            .expect("read store dir")
            .flatten()
            .any(|e| e.file_name().to_string_lossy().starts_with(".tmp-"));
        killed_mid_commit += usize::from(mid_commit);
        let entries = store.list().expect("list after kill");
        let mut steps = Vec::new();
        for e in &entries {
            assert_eq!(
                e.validity,
                joyra_checkpoint::Validity::Valid,
                "round {round}: {} is partial",
                e.id
            );
            let l = store.load(e.id.as_str()).expect("valid checkpoint loads");
            let step = l.manifest().step;
            assert_eq!(
                l.model().get("layers.0.w").unwrap().data,
                &tensor(step, 0)[..],
                "round {round}"
            );
            assert_eq!(
                l.model().get("layers.1.w").unwrap().data,
                &tensor(step, 1)[..],
                "round {round}"
            );
            assert_eq!(
                l.optim().get("adamw.m.layers.0.w").unwrap().data,
                &tensor(step, 2)[..],
                "round {round}"
            );
            steps.push(step);
        }
        steps.sort();
        for w in steps.windows(2) {
            assert_eq!(
                w[0] + 1,
                w[1],
                "round {round}: a committed step vanished: {steps:?}"
            );
        }
        let newest = steps.last().copied().unwrap_or(0);
        assert!(
            newest >= highest_seen,
            "round {round}: a committed checkpoint disappeared"
        );
        if highest_seen > 0 {
            assert!(
                steps.contains(&highest_seen),
                "round {round}: step {highest_seen} vanished"
            );
        }
        highest_seen = newest;
        match store.latest().expect("read LATEST") {
            Some(latest) => {
                store
                    .verify(latest.as_str())
                    .expect("LATEST names a valid checkpoint");
                let s = store.load(latest.as_str()).unwrap().manifest().step;
                assert!(
                    s == newest || s + 1 == newest,
                    "round {round}: LATEST {s} lags newest {newest}"
                );
            }
            // A kill between the first rename and the first LATEST write leaves one checkpoint
            // and no pointer; `latest_valid` must still find it.
            None => assert!(
                newest <= 1,
                "round {round}: checkpoints up to {newest} but no LATEST"
            ),
        }
        if newest > 0 {
            let (_, l) = store
                .latest_valid()
                .expect("latest_valid")
                .expect("a valid checkpoint");
            assert!(
                l.manifest().step + 1 >= newest,
                "round {round}: latest_valid is stale"
            );
        }
        // Keep the disk use bounded; retention keeps LATEST, so the checks above still hold.
        if round % 10 == 9 {
            let policy = joyra_checkpoint::Retention {
                keep_last: 3,
                ..Default::default()
            };
            store.apply_retention(&policy).expect("retention");
            assert!(store.list().expect("list").len() <= 3);
        }
    }
    eprintln!("{kills} kills, {killed_mid_commit} landed inside a commit (a temporary directory was left)");
    assert!(
        highest_seen > 0,
        "no commit ever completed; the kill window is too short"
    );
    assert!(
        killed_mid_commit >= 1,
        "only {killed_mid_commit} of {kills} kills hit a commit in progress"
    );
}
