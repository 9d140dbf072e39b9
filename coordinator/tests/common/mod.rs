//! The harness the coordinator's process tests share: a [`World`] (a key namespace, a
//! loopback endpoint, a temporary directory and the `joyra` processes started in it, killed
//! when it drops), the `joyra` clients' calls (submit, status, logs, waits on a job's
//! state), the job specs the tests submit and the readers of what the jobs wrote.
//!
//! It must hold no test: each test file (`mod common;`) keeps only its tests, and helpers
//! more than one file needs come here.

// Each test binary compiles this module and uses a part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use joyra_checkpoint::Store;
use joyra_wire::{ClientResponse, JobStatus};

/// The `joyra` binary under test.
pub const JOYRA: &str = env!("CARGO_BIN_EXE_joyra");

/// A loopback TCP port free at the moment of asking.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// One test's world: a namespace, an endpoint, a directory, and the processes it started.
pub struct World {
    /// The key namespace (`joyra/test-<name>-<pid>`).
    pub ns: String,
    /// The coordinator's endpoint (`tcp/127.0.0.1:<free port>`).
    pub endpoint: String,
    /// With TLS: the `joyra keys cluster` directory; each process runs with
    /// `--zenoh-config <dir>/<identity>.json5`.
    pub tls: Option<PathBuf>,
    /// The user clients act as (`--user`; with TLS, the certificate they use).
    pub user: String,
    dir: tempfile::TempDir,
    children: Vec<(String, Child)>,
    /// Every label ever started (their logs are dumped on failure, killed ones too).
    labels: Vec<String>,
}

impl World {
    /// A fresh world named `name` (the name goes into the namespace).
    pub fn new(name: &str) -> World {
        World {
            ns: format!("joyra/test-{name}-{}", std::process::id()),
            endpoint: format!("tcp/127.0.0.1:{}", free_port()),
            tls: None,
            user: "tester".into(),
            dir: tempfile::tempdir().expect("tempdir"),
            children: Vec::new(),
            labels: Vec::new(),
        }
    }

    /// A world on mutual TLS with access control: `joyra keys cluster` makes identities
    /// `coordinator`, the `workers`, the `clients`, the `admins` and the `robots` (clients
    /// act as the first client).
    pub fn secure(
        name: &str,
        workers: &[&str],
        clients: &[&str],
        admins: &[&str],
        robots: &[&str],
    ) -> World {
        let mut w = World::new(name);
        let dir = w.path().join("keys");
        let mut args = vec!["keys", "cluster", "--out", dir.to_str().expect("utf-8")];
        args.extend(["--namespace", &w.ns]);
        for (flag, names) in [
            ("--worker", workers),
            ("--client", clients),
            ("--admin", admins),
            ("--robot", robots),
        ] {
            for n in names {
                args.extend([flag, n]);
            }
        }
        let out = Command::new(JOYRA)
            .args(&args)
            .output()
            .expect("keys cluster");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        w.endpoint = w.endpoint.replace("tcp/", "tls/");
        w.tls = Some(dir);
        w.user = clients[0].to_string();
        w
    }

    /// `--zenoh-config FILE` for identity `name` in a TLS world (nothing otherwise).
    pub fn zenoh_args(&self, name: &str) -> Vec<String> {
        match &self.tls {
            Some(d) => vec![
                "--zenoh-config".into(),
                d.join(format!("{name}.json5"))
                    .to_str()
                    .expect("utf-8")
                    .into(),
            ],
            None => Vec::new(),
        }
    }

    /// The world's directory (logs `<label>.log`, the journal under `state/`).
    pub fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Starts `joyra ARGS` labelled `label`, its stderr to `<label>.log`.
    pub fn spawn(&mut self, label: &str, args: &[&str]) {
        let log =
            std::fs::File::create(self.path().join(format!("{label}.log"))).expect("log file");
        let child = Command::new(JOYRA)
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("spawn joyra");
        self.children.push((label.to_string(), child));
        if !self.labels.iter().any(|l| l == label) {
            self.labels.push(label.to_string());
        }
    }

    /// Starts `joyra coordinator` listening on the endpoint, its journal under `state/`, a
    /// 500 ms replacement grace.
    pub fn coordinator(&mut self) {
        self.coordinator_with(&[]);
    }

    /// [`World::coordinator`] with `extra` arguments.
    pub fn coordinator_with(&mut self, extra: &[&str]) {
        let state = self.path().join("state");
        let state = state.to_str().expect("utf-8 path").to_string();
        let root = self.path().to_str().expect("utf-8 path").to_string();
        let (ns, ep) = (self.ns.clone(), self.endpoint.clone());
        let tls = self.zenoh_args("coordinator");
        let mut args: Vec<&str> = Vec::new();
        args.extend_from_slice(&[
            "coordinator",
            "--namespace",
            &ns,
            "--listen",
            &ep,
            "--state-dir",
            &state,
            "--replacement-grace-ms",
            "500",
            "--storage-root",
            &root,
        ]);
        args.extend(tls.iter().map(String::as_str));
        args.extend_from_slice(extra);
        self.spawn("coordinator", &args);
    }

    /// Starts `joyra worker --id ID` on host `testhost` with `runner_args` (its training loop).
    pub fn worker_with(&mut self, id: &str, runner_args: &[&str]) {
        let (ns, ep) = (self.ns.clone(), self.endpoint.clone());
        let tls = self.zenoh_args(id);
        let mut args: Vec<&str> = Vec::new();
        args.extend_from_slice(&[
            "worker",
            "--namespace",
            &ns,
            "--connect",
            &ep,
            "--id",
            id,
            "--host",
            "testhost",
        ]);
        args.extend_from_slice(runner_args);
        args.extend(tls.iter().map(String::as_str));
        self.spawn(id, &args);
    }

    /// A worker on the synthetic training loop, sleeping `step_delay_ms` per step.
    pub fn worker(&mut self, id: &str, step_delay_ms: u64) {
        let delay = step_delay_ms.to_string();
        self.worker_with(id, &["--runner", "synthetic", "--step-delay-ms", &delay]);
    }

    /// A worker on the real model (the default runner, named anyway).
    pub fn model_worker(&mut self, id: &str) {
        self.worker_with(id, &["--runner", "model"]);
    }

    /// kill −9 of a process this world started.
    pub fn kill(&mut self, label: &str) {
        let (_, child) = self
            .children
            .iter_mut()
            .find(|(l, _)| l == label)
            .expect("a process with that label");
        child.kill().expect("SIGKILL");
        let _ = child.wait();
        self.children.retain(|(l, _)| l != label);
    }

    /// Waits at most `limit` for a process this world started to exit; its status.
    pub fn wait_exit(&mut self, label: &str, limit: Duration) -> Option<std::process::ExitStatus> {
        let start = Instant::now();
        loop {
            let (_, child) = self
                .children
                .iter_mut()
                .find(|(l, _)| l == label)
                .expect("a process with that label");
            if let Ok(Some(status)) = child.try_wait() {
                self.children.retain(|(l, _)| l != label);
                return Some(status);
            }
            if start.elapsed() > limit {
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Sends `signal` (e.g. `-STOP`) to a process this world started.
    pub fn signal(&self, label: &str, signal: &str) {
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

    /// Runs the client `joyra ARGS --namespace … --connect …` to its end.
    pub fn client(&self, args: &[&str]) -> Output {
        self.client_as(&self.user, args)
    }

    /// [`World::client`] as `user` (with TLS, with that user's certificate).
    pub fn client_as(&self, user: &str, args: &[&str]) -> Output {
        let mut all: Vec<&str> = args.to_vec();
        all.extend([
            "--namespace",
            &self.ns,
            "--connect",
            &self.endpoint,
            "--user",
            user,
        ]);
        let tls = self.zenoh_args(user);
        all.extend(tls.iter().map(String::as_str));
        Command::new(JOYRA)
            .args(&all)
            .env("RUST_LOG", "warn")
            .output()
            .expect("run joyra client")
    }

    /// A world with a coordinator, one synthetic worker `w0` (200 ms a step) and a job
    /// `name` of one 1000-step stage submitted to them (long enough to act on mid-run);
    /// returns the world, the spec file and the job id.
    pub fn with_long_job(name: &str) -> (World, PathBuf, String) {
        let mut w = World::new(name);
        w.coordinator();
        w.worker("w0", 200);
        let spec = w.spec(name, 1, 1000, 1, 1);
        let job = w.submit(&spec);
        assert!(job.starts_with(&format!("{name}-")), "{job}");
        (w, spec, job)
    }

    /// `joyra job submit SPEC EXTRA…`, which must succeed; returns the job id it prints.
    pub fn submit_with(&self, spec: &Path, extra: &[&str]) -> String {
        let mut args = vec!["submit", spec.to_str().expect("utf-8")];
        args.extend_from_slice(extra);
        let out = self.client(&args);
        if !out.status.success() {
            self.dump_logs();
            panic!("submit: {}", String::from_utf8_lossy(&out.stderr));
        }
        String::from_utf8_lossy(&out.stdout).trim().to_string()
    }

    /// `joyra job submit SPEC`, which must succeed; returns the job id it prints.
    pub fn submit(&self, spec: &Path) -> String {
        self.submit_with(spec, &[])
    }

    /// Every job's status (`joyra job status --json`).
    pub fn statuses(&self) -> Vec<JobStatus> {
        let out = self.client(&["status", "--json"]);
        assert!(
            out.status.success(),
            "status: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        match serde_json::from_slice::<ClientResponse>(&out.stdout) {
            Ok(ClientResponse::Status { jobs }) => jobs,
            other => panic!("status answer {other:?}"),
        }
    }

    /// One job's status (`joyra job status JOB --json`).
    pub fn status(&self, job: &str) -> JobStatus {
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

    /// Polls `job`'s status until `f` holds; past `limit` dumps the logs and fails naming
    /// `what`.
    pub fn wait_for(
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

    /// `job`'s journal lines (`joyra job logs JOB`).
    pub fn logs(&self, job: &str) -> String {
        let out = self.client(&["logs", job]);
        assert!(
            out.status.success(),
            "logs: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// Waits until the process labelled `label` has logged `needle` at least `n` times.
    pub fn wait_log(&self, label: &str, needle: &str, n: usize, limit: Duration) {
        let start = Instant::now();
        while self.process_log(label).matches(needle).count() < n {
            if start.elapsed() > limit {
                self.dump_logs();
                panic!("waited {limit:?} for {n} × {needle:?} in {label}'s log");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// What the process labelled `label` wrote to its stderr so far.
    pub fn process_log(&self, label: &str) -> String {
        std::fs::read_to_string(self.path().join(format!("{label}.log"))).unwrap_or_default()
    }

    /// Prints the last 60 lines of every process's log (for a failing test's output).
    pub fn dump_logs(&self) {
        for label in &self.labels {
            let text = self.process_log(label);
            let tail: Vec<&str> = text.lines().rev().take(60).collect();
            eprintln!("---- {label} (last 60 lines) ----");
            for l in tail.iter().rev() {
                eprintln!("{l}");
            }
        }
    }

    /// Writes a synthetic-loop job spec `<name>.toml`: `stages` stages of `steps` steps,
    /// `workers` wanted, `min` allowed, checkpoints every 3 steps.
    pub fn spec(&self, name: &str, stages: usize, steps: u64, workers: u32, min: u32) -> PathBuf {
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
        let path = self.path().join(format!("{name}.toml"));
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

/// `joyra train --local --runner RUNNER SPEC`, which must succeed.
pub fn train_local(runner: &str, spec: &Path) {
    let out = Command::new(JOYRA)
        .args([
            "train",
            "--local",
            "--runner",
            runner,
            spec.to_str().expect("utf-8"),
        ])
        .env("RUST_LOG", "warn")
        .output()
        .expect("train --local");
    assert!(
        out.status.success(),
        "train --local: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The final parameters of a finished synthetic job (its last stage's final checkpoint).
pub fn final_params(status: &JobStatus) -> Vec<u8> {
    let ck = status.last_checkpoint.as_ref().expect("a final checkpoint");
    std::fs::read(ck.join("params.bin")).expect("params.bin")
}

/// The same synthetic job, uninterrupted, in local mode: the reference every resumed run
/// must match.
pub fn reference_params(world: &World, spec: &Path) -> Vec<u8> {
    let local_dir = world.path().join("reference");
    std::fs::create_dir_all(&local_dir).expect("dir");
    let copy = local_dir.join("job.toml");
    std::fs::copy(spec, &copy).expect("copy spec");
    train_local("synthetic", &copy);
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

/// The real-model job spec `fault`: tiny model, three stages of `steps` steps on the four
/// sources under `data`, checkpoints every 2 steps, W = 2 wanted, 1 required.
pub fn model_spec_text(data: &Path, steps: u64) -> String {
    let mut s = format!(
        "name = \"fault\"\nseed = 5\nrun_dir = \"run\"\n[model]\nconfig = \"tiny\"\n\
         [data]\nroot = \"{}\"\n\
         sources = [{{ name = \"web\" }}, {{ name = \"human\" }}, {{ name = \"sim\" }}, {{ name = \"real\" }}]\n\
         [checkpoint]\nevery_steps = 2\nkeep_last = 8\n\
         [workers]\ncount = 2\nmin_count = 1\ncollective_deadline_ms = 5000\nstep_timeout_ms = 60000\n",
        data.display()
    );
    let stages = [
        (
            "nll",
            "web = 0.4, human = 0.2, sim = 0.4",
            "peak = 1e-3, warmup_steps = 1, floor = 1e-4",
        ),
        (
            "nll_flow",
            "web = 0.1, human = 0.2, sim = 0.3, real = 0.4",
            "peak = 5e-4, warmup_steps = 1, floor = 5e-5",
        ),
        (
            "flow",
            "real = 1.0",
            "peak = 2e-4, warmup_steps = 0, floor = 2e-5",
        ),
    ];
    for (loss, weights, lr) in stages {
        s.push_str(&format!(
            "[[stages]]\nloss = \"{loss}\"\nsteps = {steps}\nglobal_batch = 8\nmicro_batches = 2\n\
             lr = {{ {lr} }}\nmixture = {{ weights = {{ {weights} }} }}\n"
        ));
        if loss == "nll_flow" {
            s.push_str("alpha = 0.5\n");
        }
    }
    s
}

/// The model tensors of a checkpoint directory, by name, as bits.
pub fn model_bits(ck: &Path) -> Vec<(String, Vec<usize>, Vec<u32>)> {
    let store = Store::open(ck.parent().expect("a store directory")).expect("open store");
    let id = ck
        .file_name()
        .and_then(|n| n.to_str())
        .expect("a UTF-8 checkpoint id");
    let loaded = store.load(id).expect("load checkpoint");
    let mut out: Vec<(String, Vec<usize>, Vec<u32>)> = loaded
        .model()
        .tensors()
        .expect("model tensors")
        .into_iter()
        .map(|t| {
            (
                t.name.to_string(),
                t.shape.to_vec(),
                t.data.iter().map(|x| x.to_bits()).collect(),
            )
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The one job directory under `<run>/checkpoints`.
pub fn job_checkpoints(run: &Path) -> Option<PathBuf> {
    std::fs::read_dir(run.join("checkpoints"))
        .ok()?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.is_dir())
}

/// The newest verified checkpoint of stage 3 under a run directory.
pub fn final_checkpoint(run: &Path) -> PathBuf {
    let job = job_checkpoints(run).expect("a job directory of checkpoints");
    let store = Store::open(job.join("stage3")).expect("stage-3 store");
    let (id, _) = store
        .latest_valid()
        .expect("list stage 3")
        .expect("a verified stage-3 checkpoint");
    store.dir(id.as_str())
}
