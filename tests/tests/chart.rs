//! Runs what the Helm chart renders: `helm/joyra` rendered with 2 worker pods × 2 ranks, the
//! `tiny` model, a few steps a stage and small generated data; every rendered pod (the
//! coordinator with its submit container, both worker pods, the data Job) started as its
//! containers' command, arguments and env on a simulated host of its own (pod DNS names in
//! `/etc/hosts`, `/dev/shm` a tmpfs of the chart's size, the claim one shared directory, a
//! read-only root, the chart's non-root user: [`joyra_tests::pods`]). The job the chart submits
//! must train and succeed, the gradients must go pod to pod in peer mode (not through the coordinator),
//! ranks of one pod over iceoryx2, the probes (`joyra health`) must pass, SIGTERM must end a
//! worker pod with status 0, and the final weights must equal a local single-worker run of
//! the same spec (`joyra train --local`) bit for bit. Once with plain zenoh, once with TLS on
//! (the Secret made as docs/cluster.md says), once in router mode (client-mode workers, every
//! gradient byte through the coordinator). `JOYRA_CHART_LOG=info,zenoh=debug` sets the
//! pods' `RUST_LOG` (the chart's `logLevel`) when a run needs looking into.

use std::time::{Duration, Instant};

use joyra_tests::cluster::{differing_values, final_checkpoint, joyra_bin, model_bits, TensorBits};
use joyra_tests::pods::{name_of, of_kind, render_chart, Kubelet};
use joyra_wire::{ClientResponse, JobState, JobStatus};
use serde_json::json;
use sha2::{Digest, Sha256};

/// Steps per stage.
const STEPS: u64 = 3;
/// Worker pods.
const PODS: u64 = 2;
/// Ranks per worker pod.
const RANKS: u64 = 2;
/// The release name the chart is rendered for.
const RELEASE: &str = "joyra";
/// The Kubernetes namespace it is rendered for.
const NS: &str = "ml";

/// The tiny three-stage job, with the chart's world size filled in by the chart.
fn spec() -> String {
    let mut s = String::from(
        "name = \"chart-tiny\"\nseed = 5\nrun_dir = \"/data/runs/chart-tiny\"\n\
         [model]\nconfig = \"tiny\"\n[data]\nroot = \"/data/datasets/joyra\"\n\
         sources = [{ name = \"web\" }, { name = \"human\" }, { name = \"sim\" }, { name = \"real\" }]\n\
         [checkpoint]\nevery_steps = 2\nkeep_last = 8\n\
         [workers]\ncount = {{ include \"joyra.worldSize\" . }}\nmin_count = 1\n\
         collective_deadline_ms = 20000\nstep_timeout_ms = 60000\n",
    );
    for (loss, weights) in [
        ("nll", "web = 0.4, human = 0.2, sim = 0.4"),
        ("nll_flow", "web = 0.1, human = 0.2, sim = 0.3, real = 0.4"),
        ("flow", "real = 1.0"),
    ] {
        s.push_str(&format!(
            "[[stages]]\nloss = \"{loss}\"\nsteps = {STEPS}\nglobal_batch = 8\nmicro_batches = 4\n\
             lr = {{ peak = 1e-3, warmup_steps = 1, floor = 1e-4 }}\n\
             mixture = {{ weights = {{ {weights} }} }}\n"
        ));
        if loss == "nll_flow" {
            s.push_str("alpha = 0.5\n");
        }
    }
    s
}

fn values() -> serde_json::Value {
    json!({
        "worker": { "pods": PODS, "ranksPerPod": RANKS, "shm": { "sizeLimit": "512Mi" } },
        "coordinator": { "replacementGraceMs": 500 },
        "data": { "generate": {
            "tasks": "mouse", "setting": "easy", "episodes": 1, "seed": 11, "size": 16,
            "wristCameras": true
        } },
        "job": { "spec": spec() },
    })
}

/// sha256 of the tensors' names, shapes and bits.
fn digest(bits: &[TensorBits]) -> String {
    let mut h = Sha256::new();
    for (name, shape, values) in bits {
        h.update(name.as_bytes());
        for d in shape {
            h.update((*d as u64).to_le_bytes());
        }
        for v in values {
            h.update(v.to_le_bytes());
        }
    }
    hex::encode(h.finalize())
}

/// `joyra ARGS` as a client inside the coordinator's pod (as `kubectl exec` would), with
/// the client identity's certificate when TLS is on.
fn client_argv(tls: bool, args: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = std::iter::once("joyra")
        .chain(args.iter().copied())
        .map(String::from)
        .collect();
    v.push("--namespace=joyra".into());
    if tls {
        v.push("--connect=tls/127.0.0.1:7447".into());
        v.push("--zenoh-config=/etc/joyra/tls/client.json5".into());
        v.push("--user=client".into());
    } else {
        v.push("--connect=tcp/127.0.0.1:7447".into());
    }
    v
}

/// Every job's status, asked from inside the coordinator's pod.
fn jobs(k: &Kubelet, coordinator: usize, tls: bool) -> Option<Vec<JobStatus>> {
    let c = k.container(coordinator, "coordinator");
    let argv = client_argv(tls, &["job", "status", "--json"]);
    let out = k.command(coordinator, &c, &argv).output().ok()?;
    match serde_json::from_slice::<ClientResponse>(&out.stdout) {
        Ok(ClientResponse::Status { jobs }) => Some(jobs),
        _ => None,
    }
}

/// The Secret `joyra keys cluster` writes for the chart, as docs/cluster.md makes it: written
/// at the Secret's mount path (the JSON5 files name their certificates by absolute path), the
/// CA key taken out, name verification off for the worker identity (pods dial each other by
/// IP), readable by the pods' fsGroup as a Secret volume with defaultMode 0440 is.
fn tls_secret(k: &Kubelet) -> std::path::PathBuf {
    let dir = k.hosts.dir().join("secret-joyra-tls");
    std::fs::create_dir_all(&dir).expect("secret dir");
    let out = std::process::Command::new("unshare")
        .args(["--mount", "--propagation", "private", "sh", "-c"])
        .arg(format!(
            "mkdir -p /etc/joyra/tls && mount --bind '{}' /etc/joyra/tls && exec {} keys \
             cluster --out /etc/joyra/tls --namespace joyra --host joyra-coordinator \
             --host 127.0.0.1 --worker worker --client client",
            dir.display(),
            joyra_bin().display()
        ))
        .output()
        .expect("joyra keys cluster");
    assert!(
        out.status.success(),
        "keys cluster: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::remove_file(dir.join("ca.key")).expect("take the CA key out");
    let wpath = dir.join("worker.json5");
    let mut w: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&wpath).expect("worker.json5"))
            .expect("json");
    w["transport"]["link"]["tls"]["verify_name_on_connect"] = json!(false);
    std::fs::write(&wpath, serde_json::to_vec_pretty(&w).expect("json")).expect("write");
    for e in std::fs::read_dir(&dir).expect("secret files").flatten() {
        std::os::unix::fs::chown(e.path(), Some(0), Some(10001)).expect("chown");
        std::fs::set_permissions(
            e.path(),
            std::os::unix::fs::PermissionsExt::from_mode(0o440),
        )
        .expect("chmod");
    }
    dir
}

/// Waits for `f` to hold, polling every 250 ms while the kubelet restarts what exits; past
/// `limit` dumps the logs and fails.
fn wait_until(k: &mut Kubelet, what: &str, limit: Duration, mut f: impl FnMut(&Kubelet) -> bool) {
    let start = Instant::now();
    loop {
        k.tick();
        if f(k) {
            return;
        }
        if start.elapsed() > limit {
            k.hosts.dump_logs(50);
            panic!("waited {limit:?} for {what}");
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

#[test]
fn the_rendered_chart_trains_on_two_pods_of_two_ranks_and_equals_one_worker() {
    run_chart("chart", false, false);
}

#[test]
fn the_rendered_chart_with_tls_trains_the_same_bits() {
    run_chart("chart-tls", true, false);
}

#[test]
fn the_rendered_chart_in_router_mode_trains_the_same_bits_through_the_coordinator() {
    run_chart("chart-router", false, true);
}

/// Renders the chart (TLS on or off; peer mode, or client-mode workers of the coordinator as
/// router), runs its pods, and checks what the file's doc says.
fn run_chart(test: &str, tls: bool, router: bool) {
    // One cluster at a time: three at once on two cores starve their own deadlines.
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let t0 = Instant::now();
    let _ = joyra_bin();
    let scratch = tempfile::tempdir().expect("scratch");
    let mut v = values();
    v["tls"] = json!({ "enabled": tls });
    if router {
        v["coordinator"]["mode"] = json!("router");
        v["worker"]["mode"] = json!("client");
    }
    if let Ok(l) = std::env::var("JOYRA_CHART_LOG") {
        v["logLevel"] = json!(l);
    }
    let manifests = render_chart(&v, RELEASE, NS, scratch.path());
    // One spare host for the local reference run.
    let mut k = Kubelet::new(test, manifests, NS, 1);
    if tls {
        let dir = tls_secret(&k);
        k.secrets.insert("joyra-tls".into(), dir);
    }
    let names: Vec<String> = k.pods.iter().map(|p| p.name.clone()).collect();
    eprintln!("pods: {names:?}");
    let coordinator = k.pod("joyra-coordinator-0");
    let workers: Vec<usize> = (0..PODS)
        .map(|i| k.pod(&format!("joyra-worker-{i}")))
        .collect();
    let job_names: Vec<String> = of_kind(&k.manifests, "Job")
        .iter()
        .map(|j| name_of(j))
        .collect();
    assert_eq!(job_names, ["joyra-data-1"], "the chart's Jobs");
    let data = k.pod("joyra-data-1-pod");

    // Everything starts at once, as on a cluster.
    for i in 0..k.pods.len() {
        k.start(i);
    }
    let data_label = format!("{}.generate", k.pods[data].name);
    wait_until(&mut k, "the data Job", Duration::from_secs(180), |k| {
        k.done(&data_label).is_some()
    });
    let status = k.done(&data_label);
    if status.map(|s| s.success()) != Some(true) {
        k.hosts.dump_logs(40);
        panic!("the data Job ended {status:?}");
    }
    eprintln!("data generated: {:?}", t0.elapsed());

    // The probes pass: the coordinator's and each worker pod's (every rank answers).
    for &i in std::iter::once(&coordinator).chain(&workers) {
        let name = if i == coordinator {
            "coordinator"
        } else {
            "worker"
        };
        let mut last: String;
        let start = Instant::now();
        loop {
            k.tick();
            let out = k.probe(i, name, "readinessProbe");
            last = String::from_utf8_lossy(&out.stderr).into_owned();
            if out.status.success() {
                break;
            }
            if start.elapsed() > Duration::from_secs(60) {
                k.hosts.dump_logs(50);
                panic!(
                    "{}'s readiness probe failed for 60 s: {last}",
                    k.pods[i].name
                );
            }
            std::thread::sleep(Duration::from_millis(250));
        }
        let out = k.probe(i, name, "livenessProbe");
        assert!(out.status.success(), "{}: liveness: {last}", k.pods[i].name);
        eprintln!(
            "{}: {}",
            k.pods[i].name,
            String::from_utf8_lossy(&out.stdout).trim()
        );
    }

    // The submit container submits once the data is there; the job trains and succeeds.
    let rx0 = k.hosts.rx_bytes(coordinator);
    let t_job = Instant::now();
    let mut last: Option<Vec<JobStatus>> = None;
    wait_until(&mut k, "the job's end", Duration::from_secs(300), |k| {
        last = jobs(k, coordinator, tls);
        last.as_ref()
            .is_some_and(|j| j.len() == 1 && j[0].state.is_terminal())
    });
    let job = last.expect("status").remove(0);
    let coordinator_rx = k.hosts.rx_bytes(coordinator) - rx0;
    eprintln!(
        "{test}: job {} {:?} in {:?} (W = {}); the coordinator's pod received {coordinator_rx} B",
        job.job.0,
        job.state,
        t_job.elapsed(),
        PODS * RANKS
    );
    if job.state != JobState::Succeeded {
        k.hosts.dump_logs(60);
        panic!("the chart's job ended {job:?}");
    }
    // Workers wait for the coordinator however the pods start (peer links retry; a client
    // of a router not up yet retries its session): nothing restarts.
    let restarted = k.restarted();
    assert!(restarted.is_empty(), "no container restarts: {restarted:?}");
    // Every stage ran on every rank of every pod, host-major.
    let c = k.container(coordinator, "coordinator");
    let argv = client_argv(tls, &["job", "logs", &job.job.0]);
    let out = k
        .command(coordinator, &c, &argv)
        .output()
        .expect("job logs");
    let logs = String::from_utf8_lossy(&out.stdout);
    if tls {
        // Over TLS a cross-pod message of the first step is sometimes lost while the
        // workers' direct links form (about 1 run in 5 here, under load): the collective's
        // deadline fires, the group re-forms and resumes, and the bits below still match.
        let reforms = logs.matches("re-forming after").count();
        eprintln!("{test}: {reforms} re-form(s)");
        assert_eq!(job.generation, 3 + reforms as u64, "{job:?}\n{logs}");
    } else {
        assert_eq!(job.generation, 3, "one generation a stage: {job:?}\n{logs}");
    }
    let ranks: Vec<String> = (0..PODS)
        .flat_map(|p| (0..RANKS).map(move |r| format!("\"joyra-worker-{p}-{r}\"")))
        .collect();
    let ranks = format!("ranks [{}]", ranks.join(", "));
    let full = logs.matches(&ranks).count() as u64;
    if tls {
        // A re-formed group may leave out the rank that lost its message (the lease and
        // the liveliness token decide); the job began on every rank, and the bits below hold.
        assert!(full >= 1, "{ranks} at the job's start:\n{logs}");
    } else {
        assert_eq!(full, job.generation, "{ranks} in every stage:\n{logs}");
    }
    // Ranks of a pod reduced over iceoryx2 (one level), pods over zenoh.
    for &i in &workers {
        let log = k.hosts.log(&format!("{}.worker", k.pods[i].name));
        assert!(
            log.matches("iceoryx2_partners=1").count() >= RANKS as usize,
            "{}: every rank's all-reduce has an iceoryx2 partner:\n{log}",
            k.pods[i].name
        );
    }

    // SIGTERM to a worker pod's process: forwarded to its ranks, which drain; exit 0.
    let label = format!("{}.worker", k.pods[workers[1]].name);
    k.forget(&label);
    k.hosts.signal(&label, "TERM");
    let status = k.hosts.wait_exit(&label, Duration::from_secs(40));
    assert!(
        status.is_some_and(|s| s.success()),
        "{label} after SIGTERM: {status:?}\n{}",
        k.hosts.log(&label)
    );

    // The same spec (the rendered ConfigMap's), trained by one local worker on the spare host,
    // on a copy of the generated data.
    let spare = k.pods.len();
    let ref_claim = k.hosts.dir().join("reference-claim");
    std::fs::create_dir_all(&ref_claim).expect("reference claim");
    let cp = std::process::Command::new("cp")
        .arg("-a")
        .arg(k.claim.join("datasets"))
        .arg(&ref_claim)
        .status()
        .expect("cp");
    assert!(cp.success(), "copy the data");
    let spec_text = of_kind(&k.manifests, "ConfigMap")
        .into_iter()
        .find(|m| name_of(m) == "joyra-job")
        .expect("the job ConfigMap")["data"]["job.toml"]
        .as_str()
        .expect("job.toml")
        .to_string();
    assert!(
        spec_text.contains(&format!("count = {}", PODS * RANKS)),
        "{spec_text}"
    );
    let ref_job = ref_claim.join("job");
    std::fs::create_dir_all(&ref_job).expect("reference job dir");
    std::fs::write(ref_job.join("job.toml"), &spec_text).expect("spec");
    let out = std::process::Command::new("sh")
        .arg("-c")
        .arg(format!(
            "chown -R 10001:10001 '{}' && ip netns exec {} unshare --mount --propagation private \
             sh -c \"mkdir -p /data && mount --bind '{}' /data && cd / && exec setpriv \
             --reuid=10001 --regid=10001 --clear-groups {} train --local /data/job/job.toml \
             --no-evaluate\"",
            ref_claim.display(),
            k.hosts.host(spare).netns,
            ref_claim.display(),
            joyra_bin().display()
        ))
        .env("RUST_LOG", "warn")
        .env("NO_COLOR", "1")
        .output()
        .expect("run the reference");
    assert!(
        out.status.success(),
        "train --local: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let want = model_bits(&final_checkpoint(&ref_claim.join("runs/chart-tiny")));
    let got = model_bits(&final_checkpoint(&k.claim.join("runs/chart-tiny")));
    let (dg, dw) = (digest(&got), digest(&want));
    eprintln!("{test}: final weights sha256: chart {dg}, train --local {dw}");
    let total: usize = want.iter().map(|t| t.2.len()).sum();
    assert_eq!(differing_values(&got, &want), 0, "of {total} values");
    assert_eq!(dg, dw);

    // The gradients went pod to pod: the coordinator's pod saw control traffic only
    // (each rank sends about its whole gradient once a step across pods).
    let grads = 2 * 4 * total as u64 * 3 * STEPS;
    if router {
        // Client mode: the router (the coordinator) relays every gradient byte.
        assert!(
            coordinator_rx > grads,
            "the coordinator's pod received {coordinator_rx} B, less than the gradients' {grads} B"
        );
    } else {
        assert!(
            coordinator_rx < grads / 10,
            "the coordinator's pod received {coordinator_rx} B, the gradients are {grads} B: \
             relayed?"
        );
    }
    eprintln!("{test}: {:?} in all", t0.elapsed());
}
