//! kill −9 of a `joyra worker` training the real VLA model (the worker's `ModelRunner`, not
//! the synthetic loop), through a `joyra coordinator` on zenoh over loopback TCP: the loss is
//! seen, the group re-forms (W = 2 → 1, then a replacement), training resumes from the last
//! checkpoint, and the final stage-3 model tensors equal an uninterrupted `joyra train
//! --local` run of the same spec bit for bit.
//!
//! It must not use the synthetic runner, and must not compare within a tolerance: the fixed
//! reduction tree over fixed micro-batches makes the resumed run bit-identical.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use joyra_checkpoint::Store;
use joyra_wire::{ClientResponse, JobState, JobStatus};

const JOYRA: &str = env!("CARGO_BIN_EXE_joyra");

/// Steps per stage; checkpoints every 2 steps.
const STEPS: u64 = 6;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// The processes this test started (killed on drop) and where their logs go.
struct Procs {
    dir: PathBuf,
    ns: String,
    endpoint: String,
    children: Vec<(String, Child)>,
}

impl Procs {
    fn spawn(&mut self, label: &str, args: &[&str]) {
        let log = std::fs::File::create(self.dir.join(format!("{label}.log"))).expect("log file");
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
        let state = self.dir.join("state");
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

    /// A worker on the real model (the default runner, named anyway).
    fn worker(&mut self, id: &str) {
        let (ns, ep) = (self.ns.clone(), self.endpoint.clone());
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
                "model",
            ],
        );
    }

    fn kill(&mut self, label: &str) {
        let (_, child) = self
            .children
            .iter_mut()
            .find(|(l, _)| l == label)
            .expect("a process with that label");
        child.kill().expect("SIGKILL");
        let _ = child.wait();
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

    fn dump_logs(&self) {
        for (label, _) in &self.children {
            let p = self.dir.join(format!("{label}.log"));
            let text = std::fs::read_to_string(p).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(40).collect();
            eprintln!("---- {label} (last 40 lines) ----");
            for l in tail.iter().rev() {
                eprintln!("{l}");
            }
        }
    }
}

impl Drop for Procs {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The job spec: tiny model, three stages of [`STEPS`] steps, W = 2 wanted, 1 required.
fn spec_text(data: &Path) -> String {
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
            "[[stages]]\nloss = \"{loss}\"\nsteps = {STEPS}\nglobal_batch = 8\nmicro_batches = 2\n\
             lr = {{ {lr} }}\nmixture = {{ weights = {{ {weights} }} }}\n"
        ));
        if loss == "nll_flow" {
            s.push_str("alpha = 0.5\n");
        }
    }
    s
}

/// The model tensors of a checkpoint directory, by name, as bits.
fn model_bits(ck: &Path) -> Vec<(String, Vec<usize>, Vec<u32>)> {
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
fn job_checkpoints(run: &Path) -> Option<PathBuf> {
    std::fs::read_dir(run.join("checkpoints"))
        .ok()?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.is_dir())
}

/// The newest verified checkpoint of stage 3 under a run directory.
fn final_checkpoint(run: &Path) -> PathBuf {
    let job = job_checkpoints(run).expect("a job directory of checkpoints");
    let store = Store::open(job.join("stage3")).expect("stage-3 store");
    let (id, _) = store
        .latest_valid()
        .expect("list stage 3")
        .expect("a verified stage-3 checkpoint");
    store.dir(id.as_str())
}

#[test]
fn a_model_worker_killed_mid_stage_resumes_bit_identically() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    let episodes = joyra_deploy::quickstart::generate_data(&data, true, 11).expect("data");
    assert!(episodes.iter().all(|(_, n)| *n > 0), "{episodes:?}");
    let spec = spec_text(&data);

    // (a) The reference: the same spec, uninterrupted, in local mode (W = 1).
    let reference = tmp.path().join("reference");
    std::fs::create_dir_all(&reference).expect("dir");
    std::fs::write(reference.join("job.toml"), &spec).expect("write spec");
    let out = Command::new(JOYRA)
        .args([
            "train",
            "--local",
            "--runner",
            "model",
            reference.join("job.toml").to_str().expect("utf-8"),
        ])
        .env("RUST_LOG", "warn")
        .output()
        .expect("train --local");
    assert!(
        out.status.success(),
        "train --local: {}",
        String::from_utf8_lossy(&out.stderr)
    );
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
    let cluster = tmp.path().join("cluster");
    std::fs::create_dir_all(&cluster).expect("dir");
    let spec_path = cluster.join("job.toml");
    std::fs::write(&spec_path, &spec).expect("write spec");
    let mut p = Procs {
        dir: cluster.clone(),
        ns: format!("joyra/test-modelfault-{}", std::process::id()),
        endpoint: format!("tcp/127.0.0.1:{}", free_port()),
        children: Vec::new(),
    };
    p.coordinator();
    p.worker("w0");
    p.worker("w1");
    let out = p.client(&["submit", spec_path.to_str().expect("utf-8")]);
    if !out.status.success() {
        p.dump_logs();
        panic!("submit: {}", String::from_utf8_lossy(&out.stderr));
    }
    let job = String::from_utf8_lossy(&out.stdout).trim().to_string();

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
            p.dump_logs();
            panic!("no stage-2 checkpoint past step 2 within 60 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    // Rank 0 (the checkpoint writer; ranks order by host, then id) goes; a replacement
    // joins, so the group goes 2 → 1 and back to 2 (or straight to the new pair).
    p.kill("w0");
    let killed_at = Instant::now();
    p.worker("w2");

    let start = Instant::now();
    let s = loop {
        let s = p.status(&job);
        if s.state.is_terminal() {
            break s;
        }
        if start.elapsed() > Duration::from_secs(90) {
            p.dump_logs();
            panic!("the job did not finish within 90 s of the kill; last status {s:?}");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    if s.state != JobState::Succeeded {
        p.dump_logs();
        panic!("the job ended {s:?}");
    }
    let logs = String::from_utf8_lossy(&p.client(&["logs", &job]).stdout).into_owned();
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
    for (g, w) in got.iter().zip(&want) {
        assert_eq!((&g.0, &g.1), (&w.0, &w.1), "tensor name and shape");
        let diff = g.2.iter().zip(&w.2).filter(|(a, b)| a != b).count();
        assert_eq!(
            diff,
            0,
            "tensor {} differs from the reference in {diff} of {} values (killed at {mid:?})",
            g.0,
            g.2.len()
        );
    }
}
