//! Crash safety of commit: a child process (this test binary re-executed with
//! `JOYRA_CKPT_CRASH_CHILD` set) commits checkpoints in a loop and announces on stdout when each
//! commit starts and when it returns (with its duration). The parent lets the first two commits of
//! every child complete (to measure how long a commit takes right now), then, as soon as the
//! next commit starts, sleeps a random delay drawn uniformly within the shortest recent commit
//! duration and SIGKILLs the child. A kill counts as landing inside a commit when the child had
//! announced the start of that commit and never announced its end; at least 50 kills must land
//! inside one. After every kill the parent checks that the store holds either the old state or
//! the new checkpoint — never a partial one — that every visible checkpoint verifies and holds
//! exactly the values of its step, and that `LATEST` names a valid checkpoint. It also records
//! in which phase of the commit each kill left the store (temporary directory with which files,
//! renamed but `LATEST` not yet moved, `LATEST` moved) and prints the histogram.
//!
//! The hook is the child harness's own stdout; the library's production path is untouched.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use joyra_checkpoint::{ManifestFields, Store, TensorRef, Validity};
use rand::{Rng, SeedableRng};

/// Set (to the store directory) in the child.
const CHILD_ENV: &str = "JOYRA_CKPT_CRASH_CHILD";
/// The first step the child commits (the parent knows what the store holds).
const NEXT_ENV: &str = "JOYRA_CKPT_CRASH_NEXT";
/// Values per tensor: three tensors, ≈ 1.5 MB per checkpoint.
const N: usize = 128 * 1024;
/// Kills that must land inside a commit.
const REQUIRED_INSIDE: usize = 50;
/// Commits each child completes (and times) before the parent aims a kill at the next one.
const WARM: u64 = 2;
/// Give up (and fail) after this many children.
const MAX_ROUNDS: usize = 120;

fn tensor(step: u64, which: u64) -> Vec<f32> {
    (0..N)
        .map(|i| (step * 1000 + which) as f32 + i as f32 * 1e-3)
        .collect()
}

fn id(step: u64) -> String {
    format!("s1-{step:06}")
}

/// The child: commit steps `NEXT, NEXT+1, …` forever, printing `START k` before and
/// `END k <micros>` after each commit.
#[test]
fn crash_child() {
    let Ok(dir) = std::env::var(CHILD_ENV) else {
        return;
    };
    let mut step: u64 = std::env::var(NEXT_ENV)
        .ok()
        .and_then(|s| s.parse().ok())
        .expect("the parent sets JOYRA_CKPT_CRASH_NEXT");
    let store = Store::open(&dir).expect("child opens the store");
    loop {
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
        let sampler = step.to_string();
        // stdout is line-buffered: each line reaches the pipe when printed.
        println!("START {step}");
        let t = Instant::now();
        store
            .commit(
                &id(step),
                &model,
                &optim,
                &fields,
                &[("sampler.json", sampler.as_bytes())],
            )
            .expect("child commit");
        println!("END {step} {}", t.elapsed().as_micros());
        step += 1;
    }
}

/// What a kill left behind, from the store's own state.
fn phase(root: &std::path::Path, store: &Store, step: u64) -> String {
    let tmp = std::fs::read_dir(root)
        .expect("read store dir")
        .flatten()
        .find(|e| e.file_name().to_string_lossy().starts_with(".tmp-"));
    if let Some(tmp) = tmp {
        let mut files: Vec<String> = std::fs::read_dir(tmp.path())
            .map(|rd| {
                rd.flatten()
                    .map(|e| e.file_name().to_string_lossy().to_string())
                    .collect()
            })
            .unwrap_or_default();
        files.sort();
        return format!("temporary dir [{}]", files.join(" "));
    }
    let present = store.dir(&id(step)).is_dir();
    let latest = store.latest().expect("read LATEST");
    match (present, latest) {
        (false, _) => "before the temporary dir".into(),
        (true, Some(l)) if l.as_str() == id(step) => "LATEST moved".into(),
        (true, _) => "renamed, LATEST not yet moved".into(),
    }
}

/// Checks every visible checkpoint and returns their steps, sorted.
fn check_store(store: &Store, round: usize) -> Vec<u64> {
    let mut steps = Vec::new();
    for e in store.list().expect("list after kill") {
        assert_eq!(
            e.validity,
            Validity::Valid,
            "round {round}: {} is partial",
            e.id
        );
        let l = store.load(e.id.as_str()).expect("valid checkpoint loads");
        let step = l.manifest().step;
        assert_eq!(e.id.as_str(), id(step), "round {round}: id and step differ");
        let get = |f: &joyra_checkpoint::TensorFile, name: &str| {
            f.get(name)
                .map(|t| t.data.to_vec())
                .expect("tensor present")
        };
        assert_eq!(
            get(l.model(), "layers.0.w"),
            tensor(step, 0),
            "round {round}"
        );
        assert_eq!(
            get(l.model(), "layers.1.w"),
            tensor(step, 1),
            "round {round}"
        );
        assert_eq!(
            get(l.optim(), "adamw.m.layers.0.w"),
            tensor(step, 2),
            "round {round}"
        );
        assert_eq!(
            l.extra("sampler.json").expect("extra file"),
            step.to_string().as_bytes(),
            "round {round}"
        );
        steps.push(step);
    }
    steps.sort();
    steps
}

#[test]
fn sigkill_inside_commit_never_leaves_a_partial_checkpoint() {
    let exe = std::env::current_exe().expect("test binary path");
    let t = tempfile::tempdir().expect("temp dir");
    let store = Store::open(t.path()).expect("open store");
    let seed: u64 = rand::thread_rng().gen();
    eprintln!("crash test seed {seed}");
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);

    // The store before each kill: its steps (all verified) and LATEST.
    let mut before: Vec<u64> = Vec::new();
    let mut recent_us: Vec<u64> = Vec::new();
    let (mut inside, mut outside) = (0usize, 0usize);
    let (mut kept_old, mut got_new) = (0usize, 0usize);
    let mut phases: BTreeMap<String, usize> = BTreeMap::new();
    let mut round = 0usize;
    while inside < REQUIRED_INSIDE {
        assert!(
            round < MAX_ROUNDS,
            "only {inside} of {round} kills landed inside a commit"
        );
        let next = before.last().copied().unwrap_or(0) + 1;
        let mut child = Command::new(&exe)
            .args(["--exact", "crash_child", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, t.path())
            .env(NEXT_ENV, next.to_string())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn child");
        let stdout = child.stdout.take().expect("child stdout is piped");
        let mut lines = BufReader::new(stdout).lines();
        let mut next_line = || -> Option<Vec<String>> {
            for l in lines.by_ref() {
                let l = l.ok()?;
                let words: Vec<String> = l.split_whitespace().map(String::from).collect();
                if matches!(words.first().map(String::as_str), Some("START" | "END")) {
                    return Some(words);
                }
            }
            None
        };
        // The first WARM commits of the child complete: they measure the commit duration now.
        let mut last_end = next - 1;
        let mut target = None;
        while let Some(w) = next_line() {
            let step = w.get(1).and_then(|s| s.parse::<u64>().ok());
            match w[0].as_str() {
                "END" => {
                    let us: u64 = w.get(2).and_then(|s| s.parse().ok()).expect("END k us");
                    recent_us.push(us);
                    if recent_us.len() > 5 {
                        recent_us.remove(0);
                    }
                    last_end = step.expect("END k us");
                }
                _ if last_end >= next + WARM - 1 => {
                    target = step;
                    break;
                }
                _ => {}
            }
        }
        let target = target.unwrap_or_else(|| panic!("round {round}: the child died early"));
        assert_eq!(target, next + WARM, "round {round}: child skipped a step");
        let window = recent_us.iter().copied().min().expect("a commit was timed");
        std::thread::sleep(Duration::from_micros(rng.gen_range(0..window.max(1))));
        child.kill().expect("SIGKILL the child");
        let status = child.wait().expect("reap child");
        assert!(
            !status.success(),
            "round {round}: the child must die by the signal"
        );
        // Commits that returned before the signal (the kill may have come after the target
        // commit returned, even after later ones).
        while let Some(w) = next_line() {
            if w[0] == "END" {
                last_end = w.get(1).and_then(|s| s.parse().ok()).expect("END k us");
            }
        }
        let in_progress = last_end + 1;
        let landed = phase(t.path(), &store, in_progress);

        // Old or new, never partial: the store holds `before` + every commit that returned,
        // plus the one in progress only if it is complete.
        let after = check_store(&store, round);
        let mut old = before.clone();
        old.extend(next..=last_end);
        let mut new = old.clone();
        new.push(in_progress);
        let is_new = after == new;
        assert!(
            after == old || is_new,
            "round {round}: store holds {after:?}, expected {old:?} or {new:?} (kill: {landed})"
        );
        if in_progress != target {
            outside += 1;
        } else {
            inside += 1;
            *phases.entry(landed.clone()).or_default() += 1;
            if is_new {
                got_new += 1;
            } else {
                kept_old += 1;
            }
        }
        let latest = store
            .latest()
            .expect("read LATEST")
            .expect("LATEST exists after a completed commit");
        store
            .verify(latest.as_str())
            .expect("LATEST names a valid checkpoint");
        let latest_step = store.load(latest.as_str()).expect("load").manifest().step;
        assert!(
            latest_step == last_end || (is_new && latest_step == in_progress),
            "round {round}: LATEST is step {latest_step} (kill: {landed})"
        );
        let (_, lv) = store
            .latest_valid()
            .expect("latest_valid")
            .expect("a valid checkpoint");
        assert_eq!(lv.manifest().step, latest_step, "round {round}");
        before = after;

        // Keep the disk use bounded; retention keeps LATEST and the newest.
        if round % 10 == 9 {
            let policy = joyra_checkpoint::Retention {
                keep_last: 2,
                ..Default::default()
            };
            store.apply_retention(&policy).expect("retention");
            before = check_store(&store, round);
            assert!(before.len() <= 3, "retention kept {before:?}");
        }
        round += 1;
    }
    eprintln!(
        "{round} kills: {inside} inside a commit ({kept_old} kept the old state, {got_new} \
         already the new), {outside} after it returned; commit window {recent_us:?} us"
    );
    for (p, n) in &phases {
        eprintln!("  {n:>3} x {p}");
    }
    assert!(inside >= REQUIRED_INSIDE);
    assert!(
        phases.keys().any(|p| p.starts_with("temporary dir")),
        "no kill left a partially written temporary directory: {phases:?}"
    );
}
