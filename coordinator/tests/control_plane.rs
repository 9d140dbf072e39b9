//! The coordinator's control plane with real processes on real transports: a `joyra
//! coordinator`, `joyra worker` processes (the synthetic training loop) and the `joyra`
//! clients, over zenoh on loopback TCP, each test in its own key namespace and temp dir.
//!
//! New tests of the service go here; tests of one module go in that module.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use joyra_wire::{ClientResponse, JobState, JobStatus};

const JOYRA: &str = env!("CARGO_BIN_EXE_joyra");

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// One test's world: a namespace, an endpoint, a directory, and the processes it started.
struct World {
    ns: String,
    endpoint: String,
    dir: tempfile::TempDir,
    children: Vec<(String, Child)>,
}

impl World {
    fn new(name: &str) -> World {
        World {
            ns: format!("joyra/test-{name}-{}", std::process::id()),
            endpoint: format!("tcp/127.0.0.1:{}", free_port()),
            dir: tempfile::tempdir().expect("tempdir"),
            children: Vec::new(),
        }
    }

    fn spawn(&mut self, label: &str, args: &[&str]) {
        let log =
            std::fs::File::create(self.dir.path().join(format!("{label}.log"))).expect("log file");
        let child = Command::new(JOYRA)
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("spawn joyra");
        self.children.push((label.to_string(), child));
    }

    fn coordinator(&mut self) {
        let state = self.dir.path().join("state");
        let state = state.to_str().expect("utf-8 path").to_string();
        let (ns, ep) = (self.ns.clone(), self.endpoint.clone());
        self.spawn(
            "coordinator",
            &[
                "coordinator",
                "--namespace",
                &ns,
                "--listen",
                &ep,
                "--state-dir",
                &state,
                "--replacement-grace-ms",
                "500",
            ],
        );
    }

    fn worker(&mut self, id: &str, step_delay_ms: u64) {
        let (ns, ep) = (self.ns.clone(), self.endpoint.clone());
        let delay = step_delay_ms.to_string();
        self.spawn(
            id,
            &[
                "worker",
                "--namespace",
                &ns,
                "--connect",
                &ep,
                "--id",
                id,
                "--host",
                "testhost",
                "--runner",
                "synthetic",
                "--step-delay-ms",
                &delay,
            ],
        );
    }

    /// kill −9 of a process this world started.
    fn kill(&mut self, label: &str) {
        let (_, child) = self
            .children
            .iter_mut()
            .find(|(l, _)| l == label)
            .expect("a process with that label");
        child.kill().expect("SIGKILL");
        let _ = child.wait();
        self.children.retain(|(l, _)| l != label);
    }

    /// Sends `signal` (e.g. `-STOP`) to a process this world started.
    fn signal(&self, label: &str, signal: &str) {
        let (_, child) = self
            .children
            .iter()
            .find(|(l, _)| l == label)
            .expect("a process with that label");
        let ok = Command::new("kill")
            .args([signal, &child.id().to_string()])
            .status()
            .expect("kill(1)")
            .success();
        assert!(ok, "kill {signal} {label}");
    }

    fn client(&self, args: &[&str]) -> Output {
        let mut all: Vec<&str> = args.to_vec();
        all.extend(["--namespace", &self.ns, "--connect", &self.endpoint]);
        Command::new(JOYRA)
            .args(&all)
            .env("RUST_LOG", "warn")
            .output()
            .expect("run joyra client")
    }

    fn submit(&self, spec: &Path) -> String {
        let out = self.client(&["submit", spec.to_str().expect("utf-8")]);
        assert!(
            out.status.success(),
            "submit: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).trim().to_string()
    }

    fn status(&self, job: &str) -> JobStatus {
        let out = self.client(&["status", job, "--json"]);
        assert!(
            out.status.success(),
            "status: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        match serde_json::from_slice::<ClientResponse>(&out.stdout) {
            Ok(ClientResponse::Status { mut jobs }) if jobs.len() == 1 => jobs.remove(0),
            other => panic!("status answer {other:?}"),
        }
    }

    fn wait_for(
        &self,
        job: &str,
        what: &str,
        limit: Duration,
        f: impl Fn(&JobStatus) -> bool,
    ) -> JobStatus {
        let start = Instant::now();
        loop {
            let s = self.status(job);
            if f(&s) {
                return s;
            }
            if start.elapsed() > limit {
                self.dump_logs();
                panic!("waited {limit:?} for {what}; last status {s:?}");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn logs(&self, job: &str) -> String {
        let out = self.client(&["logs", job]);
        assert!(
            out.status.success(),
            "logs: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    fn dump_logs(&self) {
        for (label, _) in &self.children {
            let p = self.dir.path().join(format!("{label}.log"));
            eprintln!(
                "---- {label} ----\n{}",
                std::fs::read_to_string(p).unwrap_or_default()
            );
        }
    }

    /// Writes a job spec: `stages` stages of `steps` steps, `workers` wanted, `min` allowed.
    fn spec(&self, name: &str, stages: usize, steps: u64, workers: u32, min: u32) -> PathBuf {
        let mut s = format!(
            "name = \"{name}\"\nseed = 3\nrun_dir = \"run-{name}\"\n[model]\nconfig = \"tiny\"\n\
             [data]\nroot = \"data\"\nsources = [{{ name = \"sim\" }}, {{ name = \"real\" }}]\n\
             [checkpoint]\nevery_steps = 3\nkeep_last = 2\n\
             [workers]\ncount = {workers}\nmin_count = {min}\nstep_timeout_ms = 120000\n"
        );
        for i in 0..stages {
            s.push_str(&format!(
                "[[stages]]\nsteps = {steps}\nglobal_batch = 8\nmicro_batches = 2\n\
                 lr = {{ peak = 0.05, warmup_steps = 2 }}\n\
                 mixture = {{ weights = {{ sim = {}, real = 1.0 }} }}\n",
                1.0 + i as f64
            ));
        }
        let path = self.dir.path().join(format!("{name}.toml"));
        std::fs::write(&path, s).expect("write spec");
        path
    }
}

impl Drop for World {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The final parameters of a finished job (its last stage's final checkpoint).
fn final_params(status: &JobStatus) -> Vec<u8> {
    let ck = status.last_checkpoint.as_ref().expect("a final checkpoint");
    std::fs::read(ck.join("params.bin")).expect("params.bin")
}

/// The same job, uninterrupted, in local mode: the reference every resumed run must match.
fn reference_params(world: &World, spec: &Path) -> Vec<u8> {
    let local_dir = world.dir.path().join("reference");
    std::fs::create_dir_all(&local_dir).expect("dir");
    let copy = local_dir.join("job.toml");
    std::fs::copy(spec, &copy).expect("copy spec");
    let out = Command::new(JOYRA)
        .args([
            "train",
            "--local",
            "--runner",
            "synthetic",
            copy.to_str().expect("utf-8"),
        ])
        .env("RUST_LOG", "warn")
        .output()
        .expect("train --local");
    assert!(
        out.status.success(),
        "train --local: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = local_dir.join(format!(
        "run-{}",
        spec.file_stem().expect("stem").to_string_lossy()
    ));
    let stages = std::fs::read_dir(run.join("checkpoints"))
        .expect("checkpoints")
        .flatten()
        .next()
        .expect("a job directory")
        .path();
    let mut last = None;
    for s in 1..=3 {
        let p = stages.join(format!("stage{s}/s{s}-final/params.bin"));
        if p.exists() {
            last = Some(p);
        }
    }
    std::fs::read(last.expect("a final checkpoint")).expect("params")
}

#[test]
fn submit_status_cancel_and_logs_between_processes() {
    let mut w = World::new("cancel");
    w.coordinator();
    w.worker("w0", 200);
    let spec = w.spec("long", 1, 1000, 1, 1);
    let job = w.submit(&spec);
    assert!(job.starts_with("long-"), "{job}");
    let s = w.wait_for(&job, "running", Duration::from_secs(30), |s| {
        s.state == JobState::Running && s.step >= 1
    });
    assert_eq!(s.workers, vec!["w0".to_string()]);
    let out = w.client(&["cancel", &job]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("cancelled"));
    let s = w.status(&job);
    assert_eq!(s.state, JobState::Cancelled);
    let logs = w.logs(&job);
    assert!(
        logs.contains("submitted") && logs.contains("cancelled"),
        "{logs}"
    );
    // An unknown job is a clear error, not a hang.
    let out = w.client(&["status", "nope-9"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no job nope-9"));
}

#[test]
fn a_bad_spec_is_refused_naming_the_key() {
    let w = World::new("badspec");
    let spec = w.spec("bad", 2, 5, 1, 1);
    let text = std::fs::read_to_string(&spec).expect("read");
    // The second stage's mixture gets a misspelt key.
    let idx = text.rfind("mixture = { weights").expect("a mixture");
    let bad = format!("{}mixture = {{ wieght = {{ sim = 1.0 }} }}\n", &text[..idx]);
    std::fs::write(&spec, bad).expect("write");
    let out = Command::new(JOYRA)
        .args(["validate", spec.to_str().expect("utf-8")])
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("stages[1].mixture.wieght"), "{err}");
}

#[test]
fn a_coordinator_killed_mid_job_is_restarted_and_finishes_it() {
    let mut w = World::new("restart");
    w.coordinator();
    w.worker("w0", 60);
    let spec = w.spec("restart", 2, 12, 1, 1);
    let job = w.submit(&spec);
    w.wait_for(&job, "a checkpoint", Duration::from_secs(60), |s| {
        s.state == JobState::Running && s.last_checkpoint.is_some()
    });
    w.kill("coordinator");
    std::thread::sleep(Duration::from_millis(300));
    w.coordinator();
    let s = w.wait_for(&job, "success", Duration::from_secs(120), |s| {
        s.state.is_terminal()
    });
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    assert_eq!(s.stage, 2);
    assert_eq!(final_params(&s), reference_params(&w, &spec));
}

#[test]
fn a_worker_killed_mid_stage_is_seen_and_the_job_resumes_bit_identically() {
    let mut w = World::new("kill");
    w.coordinator();
    w.worker("w0", 50);
    w.worker("w1", 50);
    let spec = w.spec("kill", 2, 15, 2, 1);
    let job = w.submit(&spec);
    let s = w.wait_for(
        &job,
        "a checkpoint in stage 1",
        Duration::from_secs(60),
        |s| s.state == JobState::Running && s.last_checkpoint.is_some() && s.workers.len() == 2,
    );
    // Kill the rank that is not rank 0 half the time, rank 0 the other: here, rank 0.
    let victim = s.workers[0].clone();
    w.kill(&victim);
    let s = w.wait_for(&job, "success", Duration::from_secs(120), |s| {
        s.state.is_terminal()
    });
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    let logs = w.logs(&job);
    assert!(
        logs.contains(&format!("re-forming after worker {victim} lost")),
        "the loss is seen through liveliness, not a timeout:\n{logs}"
    );
    assert!(logs.contains("stage 2 generation"), "{logs}");
    assert_eq!(final_params(&s), reference_params(&w, &spec));
}

#[test]
fn a_replacement_worker_takes_the_lost_ones_place() {
    let mut w = World::new("replace");
    w.coordinator();
    w.worker("w0", 50);
    w.worker("w1", 50);
    // Two workers wanted and two required: the group waits for a replacement.
    let spec = w.spec("replace", 1, 30, 2, 2);
    let job = w.submit(&spec);
    w.wait_for(&job, "a checkpoint", Duration::from_secs(60), |s| {
        s.state == JobState::Running && s.last_checkpoint.is_some()
    });
    w.kill("w1");
    let s = w.wait_for(&job, "re-forming", Duration::from_secs(30), |s| {
        s.state == JobState::Reforming
    });
    assert!(s.workers.is_empty(), "{s:?}");
    w.worker("w2", 50);
    let s = w.wait_for(&job, "the new group", Duration::from_secs(30), |s| {
        s.state == JobState::Running && s.workers.len() == 2
    });
    assert_eq!(s.workers, vec!["w0".to_string(), "w2".to_string()]);
    let s = w.wait_for(&job, "success", Duration::from_secs(120), |s| {
        s.state.is_terminal()
    });
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    assert_eq!(final_params(&s), reference_params(&w, &spec));
}

#[test]
fn a_hung_worker_is_declared_lost_by_the_lease_and_the_job_goes_on() {
    let mut w = World::new("hung");
    w.coordinator();
    w.worker("w0", 40);
    w.worker("w1", 40);
    let spec = w.spec("hung", 1, 40, 2, 1);
    let job = w.submit(&spec);
    let s = w.wait_for(&job, "a checkpoint", Duration::from_secs(60), |s| {
        s.state == JobState::Running && s.last_checkpoint.is_some() && s.workers.len() == 2
    });
    // SIGSTOP of rank 0 (the rank that reports and checkpoints): the process lives and its
    // TCP connection stays open, so only the transport lease can tell it is gone.
    let victim = s.workers[0].clone();
    w.signal(&victim, "-STOP");
    let s = w.wait_for(&job, "success", Duration::from_secs(120), |s| {
        s.state.is_terminal()
    });
    w.kill(&victim);
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    let logs = w.logs(&job);
    assert!(
        logs.contains(&format!("re-forming after worker {victim} lost")),
        "{logs}"
    );
    assert_eq!(final_params(&s), reference_params(&w, &spec));
}
