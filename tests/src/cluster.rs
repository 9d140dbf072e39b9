//! A joyra cluster on [`Hosts`]: the coordinator on host 0, `joyra worker` processes on any
//! host, the `joyra` clients run on the coordinator's host, the tiny model's job spec, the
//! data every host test trains on, and the readers of what a job wrote (model tensors as
//! bits). It must hold no test.

use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use joyra_checkpoint::Store;
use joyra_wire::{ClientResponse, JobStatus};

use crate::hosts::Hosts;

/// The zenoh port the coordinator listens on (each set of hosts has its own addresses).
pub const COORDINATOR_PORT: u16 = 7447;

/// The `joyra` binary: `$JOYRA_BIN`, else `joyra` in the target directory of this test
/// executable (`cargo test --release --workspace` builds it beside the tests).
pub fn joyra_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("JOYRA_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("the test executable's path");
    // target/<profile>/deps/<test> → target/<profile>/joyra
    let bin = exe
        .parent()
        .and_then(Path::parent)
        .map(|d| d.join("joyra"))
        .expect("a target directory above the test executable");
    assert!(
        bin.exists(),
        "{} does not exist: build it first (`cargo build --release -p joyra-coordinator`; \
         `cargo test --release --workspace` does) or set JOYRA_BIN",
        bin.display()
    );
    bin
}

/// The training data every host test shares (the tiny quickstart's four sources, seed 11),
/// generated once into the temporary directory and kept for later runs.
pub fn shared_data() -> &'static Path {
    static DATA: OnceLock<PathBuf> = OnceLock::new();
    DATA.get_or_init(|| {
        let root = std::env::temp_dir().join("joyra-host-data-v1");
        let done = root.join("complete");
        if !done.exists() {
            let tmp = root.with_extension(format!("tmp{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&tmp);
            let episodes =
                joyra_deploy::quickstart::generate_data(&tmp, true, 11).expect("generate data");
            assert!(episodes.iter().all(|(_, n)| *n > 0), "{episodes:?}");
            std::fs::write(tmp.join("complete"), b"").expect("mark the data complete");
            let _ = std::fs::remove_dir_all(&root);
            if std::fs::rename(&tmp, &root).is_err() {
                // Another test binary won the race: use its copy.
                let _ = std::fs::remove_dir_all(&tmp);
            }
        }
        root
    })
}

/// The tiny model's three-stage job spec `name`: `steps` steps a stage, a global batch of 8
/// in `micro` micro-batches, checkpoints every 2 steps, `workers` wanted, 1 required,
/// collective deadline `deadline_ms`.
pub fn model_spec_text(
    name: &str,
    data: &Path,
    steps: u64,
    workers: u32,
    micro: u32,
    deadline_ms: u64,
) -> String {
    model_spec_batch(name, data, steps, workers, (8, micro), deadline_ms)
}

/// [`model_spec_text`] with a global batch of `batch.0` samples in `batch.1` micro-batches.
pub fn model_spec_batch(
    name: &str,
    data: &Path,
    steps: u64,
    workers: u32,
    batch: (u32, u32),
    deadline_ms: u64,
) -> String {
    let (global, micro) = batch;
    let mut s = format!(
        "name = \"{name}\"\nseed = 5\nrun_dir = \"run\"\n[model]\nconfig = \"tiny\"\n\
         [data]\nroot = \"{}\"\n\
         sources = [{{ name = \"web\" }}, {{ name = \"human\" }}, {{ name = \"sim\" }}, {{ name = \"real\" }}]\n\
         [checkpoint]\nevery_steps = 2\nkeep_last = 8\n\
         [workers]\ncount = {workers}\nmin_count = 1\ncollective_deadline_ms = {deadline_ms}\n\
         step_timeout_ms = 60000\n",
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
            "[[stages]]\nloss = \"{loss}\"\nsteps = {steps}\nglobal_batch = {global}\nmicro_batches = {micro}\n\
             lr = {{ {lr} }}\nmixture = {{ weights = {{ {weights} }} }}\n"
        ));
        if loss == "nll_flow" {
            s.push_str("alpha = 0.5\n");
        }
    }
    s
}

/// Holds the machine for one timing-sensitive test: the fault tests of a file run one at a
/// time (on two cores, parallel jobs starve each other's leases and control replies).
/// Recovers from a test that panicked while holding it.
pub fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// One model tensor: name, shape, values as bits.
pub type TensorBits = (String, Vec<usize>, Vec<u32>);

/// The model tensors of a checkpoint directory, by name, as bits.
pub fn model_bits(ck: &Path) -> Vec<TensorBits> {
    let store = Store::open(ck.parent().expect("a store directory")).expect("open store");
    let id = ck
        .file_name()
        .and_then(|n| n.to_str())
        .expect("a UTF-8 checkpoint id");
    let loaded = store.load(id).expect("load checkpoint");
    let mut out: Vec<TensorBits> = loaded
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

/// How many values of `got` differ from `want` (tensor names and shapes must match).
pub fn differing_values(got: &[TensorBits], want: &[TensorBits]) -> usize {
    assert_eq!(got.len(), want.len(), "tensor count");
    got.iter()
        .zip(want)
        .map(|(g, w)| {
            assert_eq!((&g.0, &g.1), (&w.0, &w.1), "tensor name and shape");
            g.2.iter().zip(&w.2).filter(|(a, b)| a != b).count()
        })
        .sum()
}

/// The newest verified checkpoint of stage 3 under a run directory.
pub fn final_checkpoint(run: &Path) -> PathBuf {
    let job = std::fs::read_dir(run.join("checkpoints"))
        .expect("a checkpoints directory")
        .flatten()
        .map(|e| e.path())
        .find(|p| p.is_dir())
        .expect("a job directory of checkpoints");
    let store = Store::open(job.join("stage3")).expect("stage-3 store");
    let (id, _) = store
        .latest_valid()
        .expect("list stage 3")
        .expect("a verified stage-3 checkpoint");
    store.dir(id.as_str())
}

/// The final model tensors of `spec` trained uninterrupted by `joyra train --local` (W = 1)
/// on host 0 of `hosts`, in `hosts.dir()/reference`.
pub fn reference_bits(hosts: &Hosts, spec: &str) -> Vec<TensorBits> {
    let dir = hosts.dir().join("reference");
    std::fs::create_dir_all(&dir).expect("reference dir");
    let path = dir.join("job.toml");
    std::fs::write(&path, spec).expect("write spec");
    let p = path.to_str().expect("utf-8 path");
    let out = hosts.output(0, &joyra_bin(), &["train", "--local", p, "--no-evaluate"]);
    assert!(
        out.status.success(),
        "train --local: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    model_bits(&final_checkpoint(&dir.join("run")))
}

/// A coordinator (host 0) and workers on a set of hosts, in the key namespace `joyra`.
pub struct Cluster {
    /// The hosts.
    pub hosts: Hosts,
    /// The coordinator's endpoint.
    pub endpoint: String,
}

impl Cluster {
    /// `n` hosts, nothing started.
    pub fn new(test: &str, n: usize) -> Cluster {
        let hosts = Hosts::new(test, n);
        let endpoint = format!("tcp/{}:{COORDINATOR_PORT}", hosts.host(0).addr);
        Cluster { hosts, endpoint }
    }

    /// Starts `joyra coordinator` on host 0 listening on its address, its journal under
    /// `state/`, a 500 ms replacement grace, the temporary directory as its storage root, with
    /// `extra` arguments (e.g. `--mode router`).
    pub fn coordinator(&mut self, extra: &[&str]) {
        let state = self.hosts.dir().join("state");
        let state = state.to_str().expect("utf-8").to_string();
        let ep = self.endpoint.clone();
        // The jobs' directories (under the hosts' directory) and the shared data cache both
        // lie under the temporary directory: the coordinator's storage root.
        let root = std::env::temp_dir();
        let root = root.to_str().expect("utf-8").to_string();
        let mut args = vec![
            "coordinator",
            "--listen",
            &ep,
            "--state-dir",
            &state,
            "--storage-root",
            &root,
            "--replacement-grace-ms",
            "500",
        ];
        args.extend_from_slice(extra);
        let before = self
            .hosts
            .log("coordinator")
            .matches("coordinator up")
            .count();
        self.hosts.spawn(0, "coordinator", &joyra_bin(), &args);
        // Clients of a router cannot open their session before it listens.
        let start = Instant::now();
        while self
            .hosts
            .log("coordinator")
            .matches("coordinator up")
            .count()
            == before
        {
            if start.elapsed() > Duration::from_secs(30) {
                self.hosts.dump_logs(40);
                panic!("the coordinator did not come up within 30 s");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Starts `joyra worker --id ID` on host `h` in peer mode, listening on the host's
    /// address (its partners on other hosts connect to it directly).
    pub fn peer_worker(&mut self, h: usize, id: &str) {
        let listen = format!("tcp/{}:0", self.hosts.host(h).addr);
        self.worker_with(h, id, &["--listen", &listen]);
    }

    /// Starts `joyra worker --id ID --connect <coordinator>` on host `h` with `extra`.
    pub fn worker_with(&mut self, h: usize, id: &str, extra: &[&str]) {
        let (ep, host) = (self.endpoint.clone(), self.hosts.host(h).name.clone());
        let mut args = vec!["worker", "--connect", &ep, "--id", id, "--host", &host];
        args.extend_from_slice(extra);
        self.hosts.spawn(h, id, &joyra_bin(), &args);
    }

    /// Waits until the coordinator has logged every worker of `ids` as joined.
    pub fn wait_joined(&self, ids: &[&str]) {
        let start = Instant::now();
        loop {
            let log = self.hosts.log("coordinator");
            let missing: Vec<&&str> = ids
                .iter()
                .filter(|id| !log.contains(&format!("worker joined worker={id} ")))
                .collect();
            if missing.is_empty() {
                return;
            }
            if start.elapsed() > Duration::from_secs(60) {
                self.hosts.dump_logs(40);
                panic!("workers {missing:?} did not join within 60 s");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Runs the client `joyra ARGS --connect <coordinator>` on host 0.
    pub fn client(&self, args: &[&str]) -> Output {
        let mut all: Vec<&str> = args.to_vec();
        all.extend(["--connect", &self.endpoint]);
        self.hosts.output(0, &joyra_bin(), &all)
    }

    /// Writes `spec` to `<dir>/<name>/job.toml` and submits it; returns the job id.
    pub fn submit(&self, name: &str, spec: &str) -> (String, PathBuf) {
        let dir = self.hosts.dir().join(name);
        std::fs::create_dir_all(&dir).expect("job dir");
        let path = dir.join("job.toml");
        std::fs::write(&path, spec).expect("write spec");
        let out = self.client(&["submit", path.to_str().expect("utf-8")]);
        if !out.status.success() {
            self.hosts.dump_logs(40);
            panic!("submit: {}", String::from_utf8_lossy(&out.stderr));
        }
        (String::from_utf8_lossy(&out.stdout).trim().to_string(), dir)
    }

    /// One job's status (`joyra job status JOB --json`); `None` while the client cannot reach
    /// the coordinator.
    pub fn status(&self, job: &str) -> Option<JobStatus> {
        let out = self.client(&["status", job, "--json"]);
        if !out.status.success() {
            return None;
        }
        match serde_json::from_slice::<ClientResponse>(&out.stdout) {
            Ok(ClientResponse::Status { mut jobs }) if jobs.len() == 1 => Some(jobs.remove(0)),
            _ => None,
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
            if let Some(s) = s.as_ref().filter(|s| f(s)) {
                return s.clone();
            }
            if start.elapsed() > limit {
                self.hosts.dump_logs(60);
                panic!("waited {limit:?} for {what}; last status {s:?}");
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// `job`'s journal lines (`joyra job logs JOB`).
    pub fn logs(&self, job: &str) -> String {
        let out = self.client(&["logs", job]);
        String::from_utf8_lossy(&out.stdout).into_owned()
    }
}
