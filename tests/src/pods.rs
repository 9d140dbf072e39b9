//! Kubernetes pods on simulated hosts: a small kubelet for what the Helm chart renders, so a
//! test runs the chart's containers as a cluster would (`tests/tests/chart.rs`).
//!
//! [`render_chart`] renders `helm/joyra` with the given values through the chart's offline
//! renderer (Python's `helm-python-sdk`). [`Kubelet`] turns the rendered StatefulSets (one pod
//! per replica, `<name>-<ordinal>`) and Jobs (`<name>-pod`) into pods, one simulated host
//! each (its own network namespace and address: the pod IP), and starts each container's
//! `command` + `args` (with `$(VAR)` expanded from its env, as the kubelet does) with its env
//! (`fieldRef`s of the pod name, IP, namespace and node resolved) in a mount namespace of its
//! own that has:
//! - the pod's volumes at their `mountPath`s: the PersistentVolumeClaim the chart creates as
//!   one directory shared by every pod (ReadWriteMany), each StatefulSet volume claim
//!   template as a directory of the pod's own, a ConfigMap's data as files, an emptyDir as a
//!   directory of the pod's own, one of `medium: Memory` as a tmpfs of its `sizeLimit`
//!   (`/dev/shm`: iceoryx2 sees exactly what the pod would);
//! - an `/etc/hosts` that resolves every Service (`name`, `name.ns`, `name.ns.svc`,
//!   `name.ns.svc.cluster.local`: a ClusterIP Service to its one pod, a headless one's pods as
//!   `pod.service…`) and every pod's host name;
//! - the pod's name as host name, the root filesystem read-only when the container asks, and
//!   the container's `runAsUser`/`runAsGroup`/`fsGroup` (no new privileges) for the process.
//!
//! [`Kubelet::tick`] restarts containers that exit as their pod's `restartPolicy` says.
//! `joyra` is found on `PATH` (the directory of [`crate::cluster::joyra_bin`], bound at
//! `/opt/joyra-test/bin`) as in the image.
//! Mount points the chart names (`/data`, `/etc/joyra/…`, `/var/lib/joyra`) are created empty
//! on the machine's root filesystem if absent; everything else is private to the pod.
//! A Secret's files come from a directory the test names in [`Kubelet::secrets`]. A
//! Deployment or a Service port that differs from its target port panics, naming it: the
//! harness cannot run them as a cluster would.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Output};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::cluster::joyra_bin;

/// Where a container finds `joyra` (the image's `PATH` entry for it): the test's target
/// directory bound there in the pod's mount namespace.
const POD_BIN: &str = "/opt/joyra-test/bin";
use crate::hosts::Hosts;

/// The chart's directory in the repository.
pub fn chart_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../helm/joyra")
}

/// The chart's manifests rendered with `values` as release `name` in namespace `ns`, through
/// `helm/joyra/ci/render_and_lint.py --emit-json` (needs python3 with `helm-python-sdk`;
/// panics saying how to install it when it is missing).
pub fn render_chart(values: &Value, name: &str, ns: &str, scratch: &Path) -> Vec<Value> {
    let vfile = scratch.join("values.json");
    std::fs::write(&vfile, serde_json::to_vec_pretty(values).expect("values")).expect("values");
    let script = chart_dir().join("ci/render_and_lint.py");
    let out = Command::new("python3")
        .arg(&script)
        .args(["--emit-json", vfile.to_str().expect("utf-8")])
        .args(["--name", name, "--namespace", ns])
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "cannot run python3 {}: {e} (install python3)",
                script.display()
            )
        });
    assert!(
        out.status.success(),
        "rendering the chart failed ({}): {}\nThe chart test needs python3 with helm-python-sdk \
         and pyyaml: `python3 -m pip install helm-python-sdk kubernetes-validate` (.ci/run does).",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the renderer's JSON")
}

/// One pod of the rendered manifests.
#[derive(Debug, Clone)]
pub struct Pod {
    /// Its name (`<statefulset>-<ordinal>`, `<job>-pod`).
    pub name: String,
    /// The workload it belongs to (`StatefulSet/joyra-worker`).
    pub owner: String,
    /// Its labels.
    pub labels: BTreeMap<String, String>,
    /// Its pod spec.
    pub spec: Value,
    /// The StatefulSet's volume claim template names (each pod gets its own claim).
    pub claim_templates: Vec<String>,
}

/// The manifests of `kind`.
pub fn of_kind<'a>(manifests: &'a [Value], kind: &str) -> Vec<&'a Value> {
    manifests.iter().filter(|m| m["kind"] == kind).collect()
}

/// `m`'s `metadata.name`.
pub fn name_of(m: &Value) -> String {
    m["metadata"]["name"].as_str().expect("a name").to_string()
}

/// The pods the rendered workloads make (StatefulSets: one per replica; Jobs: one).
pub fn pods(manifests: &[Value]) -> Vec<Pod> {
    let mut out = Vec::new();
    for m in manifests {
        let kind = m["kind"].as_str().unwrap_or("");
        let labels = |t: &Value| -> BTreeMap<String, String> {
            t["metadata"]["labels"]
                .as_object()
                .map(|o| {
                    o.iter()
                        .map(|(k, v)| (k.clone(), v.as_str().unwrap_or("").to_string()))
                        .collect()
                })
                .unwrap_or_default()
        };
        match kind {
            "StatefulSet" => {
                let n = m["spec"]["replicas"].as_u64().unwrap_or(1);
                let claims: Vec<String> = m["spec"]["volumeClaimTemplates"]
                    .as_array()
                    .map(|a| a.iter().map(name_of).collect())
                    .unwrap_or_default();
                for i in 0..n {
                    out.push(Pod {
                        name: format!("{}-{i}", name_of(m)),
                        owner: format!("StatefulSet/{}", name_of(m)),
                        labels: labels(&m["spec"]["template"]),
                        spec: m["spec"]["template"]["spec"].clone(),
                        claim_templates: claims.clone(),
                    });
                }
            }
            "Job" => out.push(Pod {
                name: format!("{}-pod", name_of(m)),
                owner: format!("Job/{}", name_of(m)),
                labels: labels(&m["spec"]["template"]),
                spec: m["spec"]["template"]["spec"].clone(),
                claim_templates: Vec::new(),
            }),
            "Deployment" | "DaemonSet" | "ReplicaSet" => {
                panic!(
                    "{kind}/{}: the harness runs StatefulSets and Jobs only",
                    name_of(m)
                )
            }
            _ => {}
        }
    }
    out
}

/// Kubernetes' `$(VAR)` expansion of a command or argument (`$$` is a literal `$`; an
/// unknown variable stays as written).
pub fn expand(s: &str, env: &BTreeMap<String, String>) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find('$') {
        out.push_str(&rest[..i]);
        let tail = &rest[i..];
        if let Some(t) = tail.strip_prefix("$$") {
            out.push('$');
            rest = t;
        } else if let Some(end) = tail.strip_prefix("$(").and_then(|t| t.find(')')) {
            let var = &tail[2..2 + end];
            match env.get(var) {
                Some(v) => out.push_str(v),
                None => out.push_str(&tail[..3 + end]),
            }
            rest = &tail[3 + end..];
        } else {
            out.push('$');
            rest = &tail[1..];
        }
    }
    out.push_str(rest);
    out
}

/// A Kubernetes quantity (`512Mi`, `2Gi`, `1G`) as a tmpfs `size=` (bytes).
pub fn quantity_bytes(q: &str) -> u64 {
    let units = [
        ("Ki", 1u64 << 10),
        ("Mi", 1 << 20),
        ("Gi", 1 << 30),
        ("Ti", 1 << 40),
        ("k", 1000),
        ("M", 1_000_000),
        ("G", 1_000_000_000),
    ];
    for (u, f) in units {
        if let Some(n) = q.strip_suffix(u) {
            return n
                .parse::<u64>()
                .unwrap_or_else(|_| panic!("quantity {q:?}"))
                * f;
        }
    }
    q.parse().unwrap_or_else(|_| panic!("quantity {q:?}"))
}

/// What a container's mount is backed by here.
enum Backing {
    /// A directory bound at the mount path.
    Dir(PathBuf),
    /// A tmpfs of this many bytes.
    Tmpfs(u64),
}

/// The rendered pods, each on a simulated host of its own, and the claim they share.
pub struct Kubelet {
    /// The hosts: pod `i` of [`pods`](Self::pods) on host `i`, then the spare ones.
    pub hosts: Hosts,
    /// The pods.
    pub pods: Vec<Pod>,
    /// The manifests.
    pub manifests: Vec<Value>,
    /// The release's Kubernetes namespace.
    pub namespace: String,
    /// The shared claim's directory (every pod's ReadWriteMany claim).
    pub claim: PathBuf,
    /// The directory each Secret's files are in, by Secret name (the test provides them).
    pub secrets: BTreeMap<String, PathBuf>,
    hosts_file: PathBuf,
    containers: Vec<Container>,
}

/// A container the kubelet started and supervises.
struct Container {
    /// Its pod's index.
    pod: usize,
    /// Its spec.
    spec: Value,
    /// Its process's label (`<pod>.<container>`).
    label: String,
    /// When to start it again (it exited and its pod's restartPolicy says so).
    restart_at: Option<Instant>,
    /// Times it was restarted.
    restarts: u32,
    /// How it ended for good (no restart).
    done: Option<ExitStatus>,
    /// No longer supervised ([`Kubelet::forget`]).
    forgotten: bool,
}

/// The kubelet's back-off before a restart (a real one starts at 10 s and doubles; shortened
/// so a test stays short).
pub const RESTART_BACKOFF: Duration = Duration::from_secs(1);

/// The uid and gid pods run as when their security context names none (root).
const ROOT: u32 = 0;

impl Kubelet {
    /// Hosts for `pods` of `manifests` plus `spare` more, their `/etc/hosts`, and the volumes.
    pub fn new(test: &str, manifests: Vec<Value>, namespace: &str, spare: usize) -> Kubelet {
        let pods = pods(&manifests);
        let hosts = Hosts::new(test, pods.len() + spare);
        let claim = hosts.dir().join("claim");
        std::fs::create_dir_all(&claim).expect("claim dir");
        let mut k = Kubelet {
            hosts,
            pods,
            manifests,
            namespace: namespace.to_string(),
            claim,
            secrets: BTreeMap::new(),
            hosts_file: PathBuf::new(),
            containers: Vec::new(),
        };
        k.check_services();
        k.hosts_file = k.write_hosts_file();
        k
    }

    /// The index of the pod named `name`.
    pub fn pod(&self, name: &str) -> usize {
        self.pods
            .iter()
            .position(|p| p.name == name)
            .unwrap_or_else(|| panic!("no pod {name} in the rendered manifests"))
    }

    /// Each Service's ports equal its target ports (the harness resolves a Service's name to
    /// the pod's own address, with no port translation) and it selects pods that exist.
    fn check_services(&self) {
        for s in of_kind(&self.manifests, "Service") {
            let sel = s["spec"]["selector"]
                .as_object()
                .expect("a Service selector");
            let chosen: Vec<&Pod> = self.pods.iter().filter(|p| selects(sel, p)).collect();
            assert!(!chosen.is_empty(), "Service {} selects no pod", name_of(s));
            for port in s["spec"]["ports"].as_array().expect("ports") {
                let p = port["port"].as_u64().expect("a port");
                let target = match &port["targetPort"] {
                    Value::Null => p,
                    Value::Number(n) => n.as_u64().expect("a port"),
                    Value::String(named) => chosen[0].spec["containers"]
                        .as_array()
                        .expect("containers")
                        .iter()
                        .flat_map(|c| c["ports"].as_array().cloned().unwrap_or_default())
                        .find(|cp| cp["name"] == named.as_str())
                        .and_then(|cp| cp["containerPort"].as_u64())
                        .unwrap_or_else(|| {
                            panic!("Service {}: no container port {named}", name_of(s))
                        }),
                    other => panic!("Service {}: targetPort {other}", name_of(s)),
                };
                assert_eq!(
                    p,
                    target,
                    "Service {}: port {p} targets {target}; the harness needs them equal",
                    name_of(s)
                );
            }
        }
    }

    /// `/etc/hosts` for every pod: localhost, the pods, the Services.
    fn write_hosts_file(&self) -> PathBuf {
        let ns = &self.namespace;
        let mut lines = vec!["127.0.0.1 localhost".to_string()];
        let forms = |n: &str| format!("{n} {n}.{ns} {n}.{ns}.svc {n}.{ns}.svc.cluster.local");
        for (i, p) in self.pods.iter().enumerate() {
            lines.push(format!("{} {}", self.hosts.host(i).addr, p.name));
        }
        for s in of_kind(&self.manifests, "Service") {
            let sel = s["spec"]["selector"].as_object().expect("selector");
            let name = name_of(s);
            let chosen: Vec<usize> = (0..self.pods.len())
                .filter(|&i| selects(sel, &self.pods[i]))
                .collect();
            if s["spec"]["clusterIP"] == "None" {
                for i in chosen {
                    let addr = self.hosts.host(i).addr;
                    lines.push(format!(
                        "{addr} {}",
                        forms(&format!("{}.{name}", self.pods[i].name))
                    ));
                }
            } else {
                assert_eq!(
                    chosen.len(),
                    1,
                    "Service {name} balances over {} pods; the harness resolves one",
                    chosen.len()
                );
                lines.push(format!(
                    "{} {}",
                    self.hosts.host(chosen[0]).addr,
                    forms(&name)
                ));
            }
        }
        let path = self.hosts.dir().join("etc-hosts");
        std::fs::write(&path, lines.join("\n") + "\n").expect("write /etc/hosts");
        path
    }

    /// The env of `container` in pod `i` (fieldRefs resolved; literal values).
    pub fn env(&self, i: usize, container: &Value) -> BTreeMap<String, String> {
        let pod = &self.pods[i];
        let mut env = BTreeMap::new();
        for e in container["env"].as_array().cloned().unwrap_or_default() {
            let name = e["name"].as_str().expect("an env name").to_string();
            let value = if let Some(v) = e["value"].as_str() {
                expand(v, &env)
            } else if let Some(f) = e["valueFrom"]["fieldRef"]["fieldPath"].as_str() {
                match f {
                    "metadata.name" => pod.name.clone(),
                    "metadata.namespace" => self.namespace.clone(),
                    "status.podIP" => self.hosts.host(i).addr.to_string(),
                    "spec.nodeName" => format!("node-{}", self.hosts.host(i).name),
                    other => panic!(
                        "{}: env {name} from fieldRef {other} is not supported",
                        pod.name
                    ),
                }
            } else {
                panic!(
                    "{}: env {name}: only value and fieldRef are supported",
                    pod.name
                )
            };
            env.insert(name, value);
        }
        env
    }

    /// What each volume of pod `i` is backed by, creating its directory.
    fn volume(&self, i: usize, vol: &str) -> Backing {
        let pod = &self.pods[i];
        let dir = self.hosts.dir().join("pods").join(&pod.name);
        if pod.claim_templates.iter().any(|c| c == vol) {
            return Backing::Dir(owned_dir(&dir.join(format!("pvc-{vol}")), &pod.spec));
        }
        let v = pod.spec["volumes"]
            .as_array()
            .and_then(|a| a.iter().find(|v| v["name"] == vol))
            .unwrap_or_else(|| panic!("{}: no volume {vol}", pod.name));
        if let Some(claim) = v["persistentVolumeClaim"]["claimName"].as_str() {
            let pvc = of_kind(&self.manifests, "PersistentVolumeClaim")
                .into_iter()
                .find(|p| name_of(p) == claim)
                .unwrap_or_else(|| panic!("{}: claim {claim} is not in the chart", pod.name));
            let modes = pvc["spec"]["accessModes"].to_string();
            assert!(
                modes.contains("ReadWriteMany"),
                "claim {claim} ({modes}) is mounted by several pods: it must be ReadWriteMany"
            );
            return Backing::Dir(owned_dir(&self.claim, &pod.spec));
        }
        if let Some(cm) = v["configMap"]["name"].as_str() {
            let m = of_kind(&self.manifests, "ConfigMap")
                .into_iter()
                .find(|m| name_of(m) == cm)
                .unwrap_or_else(|| panic!("{}: ConfigMap {cm} is not in the chart", pod.name));
            let d = dir.join(format!("cm-{vol}"));
            std::fs::create_dir_all(&d).expect("configmap dir");
            for (k, text) in m["data"].as_object().expect("ConfigMap data") {
                std::fs::write(d.join(k), text.as_str().expect("text")).expect("configmap file");
            }
            return Backing::Dir(d);
        }
        if let Some(secret) = v["secret"]["secretName"].as_str() {
            let d = self.secrets.get(secret).unwrap_or_else(|| {
                panic!(
                    "{}: Secret {secret}: the test must provide its files",
                    pod.name
                )
            });
            return Backing::Dir(d.clone());
        }
        if v.get("emptyDir").is_some() {
            if v["emptyDir"]["medium"] == "Memory" {
                let size = v["emptyDir"]["sizeLimit"].as_str().unwrap_or_else(|| {
                    panic!("{}: memory emptyDir {vol} has no sizeLimit", pod.name)
                });
                return Backing::Tmpfs(quantity_bytes(size));
            }
            return Backing::Dir(owned_dir(&dir.join(format!("empty-{vol}")), &pod.spec));
        }
        panic!(
            "{}: volume {vol} ({v}) is not supported by the harness",
            pod.name
        )
    }

    /// The command that runs `argv` as container `container` of pod `i` would: on the pod's
    /// host, with its env, volumes, `/etc/hosts`, host name, read-only root and user.
    pub fn command(&self, i: usize, container: &Value, argv: &[String]) -> Command {
        let pod = &self.pods[i];
        let env = self.env(i, container);
        let sc = &container["securityContext"];
        let psc = &pod.spec["securityContext"];
        let id = |k: &str| sc[k].as_u64().or(psc[k].as_u64()).map(|v| v as u32);
        let uid = id("runAsUser").unwrap_or(ROOT);
        let gid = id("runAsGroup").unwrap_or(uid);
        let fs_group = psc["fsGroup"].as_u64().map(|v| v as u32).unwrap_or(gid);
        let q = |p: &Path| {
            let s = p.to_str().expect("utf-8 path");
            assert!(!s.contains('\''), "{s}: a quote in a path");
            format!("'{s}'")
        };
        let mut mounts: Vec<(String, Backing, bool)> = container["volumeMounts"]
            .as_array()
            .cloned()
            .unwrap_or_default()
            .iter()
            .map(|m| {
                let vol = m["name"].as_str().expect("a mount's volume");
                let at = m["mountPath"].as_str().expect("a mountPath").to_string();
                (
                    at,
                    self.volume(i, vol),
                    m["readOnly"].as_bool().unwrap_or(false),
                )
            })
            .collect();
        // Bind sources live under /tmp: cover /tmp last.
        mounts.sort_by_key(|(at, _, _)| (at == "/tmp", at.matches('/').count(), at.clone()));
        let mut script = String::from("set -e; ");
        // The joyra binary at a fixed path, bound before any volume covers where it lies (a
        // checkout under /tmp is hidden by the pod's /tmp emptyDir).
        let bin_dir = joyra_bin().parent().expect("a bin dir").to_path_buf();
        script.push_str(&format!(
            "mkdir -p {POD_BIN}; mount --bind {} {POD_BIN}; mount -o remount,bind,ro {POD_BIN}; ",
            q(&bin_dir)
        ));
        for (at, _, _) in &mounts {
            script.push_str(&format!("mkdir -p {}; ", q(Path::new(at))));
        }
        script.push_str(&format!(
            "mount --bind {} /etc/hosts; ",
            q(&self.hosts_file)
        ));
        for (at, backing, ro) in &mounts {
            let at = q(Path::new(at));
            match backing {
                Backing::Dir(d) => script.push_str(&format!("mount --bind {} {at}; ", q(d))),
                Backing::Tmpfs(n) => script.push_str(&format!(
                    "mount -t tmpfs -o size={n},mode=1777 joyra-pod {at}; "
                )),
            }
            if *ro {
                script.push_str(&format!("mount -o remount,bind,ro {at}; "));
            }
        }
        script.push_str(&format!("hostname {}; ", pod.name));
        if sc["readOnlyRootFilesystem"].as_bool() == Some(true) {
            script.push_str("mount -o remount,bind,ro /; ");
        }
        let nnp = if sc["allowPrivilegeEscalation"].as_bool() == Some(false) {
            "--no-new-privs"
        } else {
            ""
        };
        script.push_str(&format!(
            "cd /tmp 2>/dev/null || cd /; exec setpriv --reuid={uid} --regid={gid} \
             --groups={fs_group} {nnp} -- \"$@\""
        ));
        let argv: Vec<String> = argv.iter().map(|a| expand(a, &env)).collect();
        let path =
            format!("{POD_BIN}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin");
        let mut c = Command::new("setpriv");
        c.env_clear()
            .env("PATH", path)
            .env("HOME", "/tmp")
            .env("NO_COLOR", "1")
            .envs(&env)
            .args(["--pdeathsig", "KILL", "ip", "netns", "exec"])
            .arg(&self.hosts.host(i).netns)
            .args(["unshare", "--mount", "--uts", "--propagation", "private"])
            .args(["sh", "-c", &script, "joyra-pod"])
            .args(&argv);
        c
    }

    /// Container `name` of pod `i`.
    pub fn container(&self, i: usize, name: &str) -> Value {
        self.pods[i].spec["containers"]
            .as_array()
            .and_then(|a| a.iter().find(|c| c["name"] == name))
            .cloned()
            .unwrap_or_else(|| panic!("{}: no container {name}", self.pods[i].name))
    }

    /// The container's `command` + `args`.
    pub fn argv(container: &Value) -> Vec<String> {
        let strs = |v: &Value| -> Vec<String> {
            v.as_array()
                .map(|a| {
                    a.iter()
                        .map(|s| s.as_str().expect("a string").to_string())
                        .collect()
                })
                .unwrap_or_default()
        };
        let mut argv = strs(&container["command"]);
        argv.extend(strs(&container["args"]));
        assert!(
            !argv.is_empty(),
            "container {}: no command (the image's entrypoint)",
            container["name"]
        );
        argv
    }

    /// Starts every container of pod `i`, labelled `<pod>.<container>`.
    pub fn start(&mut self, i: usize) {
        let containers = self.pods[i].spec["containers"]
            .as_array()
            .cloned()
            .expect("containers");
        let mut memory_volumes = Vec::new();
        for c in &containers {
            for m in c["volumeMounts"].as_array().cloned().unwrap_or_default() {
                if let Backing::Tmpfs(_) = self.volume(i, m["name"].as_str().expect("name")) {
                    memory_volumes.push(m["name"].to_string());
                }
            }
        }
        let mut seen = memory_volumes.clone();
        seen.sort();
        seen.dedup();
        assert_eq!(
            seen.len(),
            memory_volumes.len(),
            "{}: a memory emptyDir mounted by several containers (the harness gives each its own)",
            self.pods[i].name
        );
        for c in containers {
            let label = format!(
                "{}.{}",
                self.pods[i].name,
                c["name"].as_str().expect("name")
            );
            let cmd = self.command(i, &c, &Self::argv(&c));
            self.hosts.spawn_command(i, &label, cmd);
            self.containers.push(Container {
                pod: i,
                spec: c,
                label,
                restart_at: None,
                restarts: 0,
                done: None,
                forgotten: false,
            });
        }
    }

    /// One round of the kubelet's loop: a container that exited is started again after
    /// [`RESTART_BACKOFF`] when its pod's `restartPolicy` (default `Always`) says so
    /// (`OnFailure`: only after a failure), else its status is kept ([`done`](Self::done)).
    pub fn tick(&mut self) {
        for n in 0..self.containers.len() {
            let c = &self.containers[n];
            if c.done.is_some() || c.forgotten {
                continue;
            }
            if let Some(at) = c.restart_at {
                if Instant::now() >= at {
                    let (pod, spec, label) = (c.pod, c.spec.clone(), c.label.clone());
                    let cmd = self.command(pod, &spec, &Self::argv(&spec));
                    self.hosts.spawn_command(pod, &label, cmd);
                    let c = &mut self.containers[n];
                    c.restart_at = None;
                    c.restarts += 1;
                }
                continue;
            }
            let label = c.label.clone();
            let policy = self.pods[c.pod].spec["restartPolicy"]
                .as_str()
                .unwrap_or("Always")
                .to_string();
            if let Some(st) = self.hosts.wait_exit(&label, Duration::ZERO) {
                let again = policy == "Always" || (policy == "OnFailure" && !st.success());
                eprintln!(
                    "kubelet: {label} exited ({st}); restartPolicy {policy}: {}",
                    if again { "restarting" } else { "done" }
                );
                let c = &mut self.containers[n];
                if again {
                    c.restart_at = Some(Instant::now() + RESTART_BACKOFF);
                } else {
                    c.done = Some(st);
                }
            }
        }
    }

    /// How container `label` ended for good, if it has.
    pub fn done(&self, label: &str) -> Option<ExitStatus> {
        self.containers.iter().find(|c| c.label == label)?.done
    }

    /// How many times container `label` was restarted.
    pub fn restarts(&self, label: &str) -> u32 {
        self.containers
            .iter()
            .find(|c| c.label == label)
            .map_or(0, |c| c.restarts)
    }

    /// Every container the kubelet restarted, with how many times.
    pub fn restarted(&self) -> Vec<(String, u32)> {
        self.containers
            .iter()
            .filter(|c| c.restarts > 0)
            .map(|c| (c.label.clone(), c.restarts))
            .collect()
    }

    /// Stops supervising container `label` (a test that signals it waits for it itself).
    pub fn forget(&mut self, label: &str) {
        for c in self.containers.iter_mut().filter(|c| c.label == label) {
            c.forgotten = true;
        }
    }

    /// Runs container `name`'s probe `which` (`readinessProbe`, `livenessProbe`) of pod `i`
    /// once, as the kubelet would exec it in the container.
    pub fn probe(&self, i: usize, name: &str, which: &str) -> Output {
        let c = self.container(i, name);
        let argv: Vec<String> = c[which]["exec"]["command"]
            .as_array()
            .unwrap_or_else(|| panic!("{}/{name}: no exec {which}", self.pods[i].name))
            .iter()
            .map(|s| s.as_str().expect("a string").to_string())
            .collect();
        // The kubelet does not expand $(VAR) in probes; the shell does ${VAR}.
        let mut cmd = self.command(i, &c, &[]);
        cmd.args(&argv);
        cmd.output().expect("run a probe")
    }
}

/// True when the Service selector `sel` selects pod `p`.
fn selects(sel: &serde_json::Map<String, Value>, p: &Pod) -> bool {
    sel.iter()
        .all(|(k, v)| p.labels.get(k).map(String::as_str) == v.as_str())
}

/// `dir`, created and owned by the pod's fsGroup user (as the kubelet makes a volume
/// writable for `fsGroup`).
fn owned_dir(dir: &Path, spec: &Value) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let psc = &spec["securityContext"];
    let uid = psc["runAsUser"].as_u64().map(|v| v as u32);
    let gid = psc["fsGroup"].as_u64().map(|v| v as u32);
    std::os::unix::fs::chown(dir, uid, gid)
        .unwrap_or_else(|e| panic!("chown {}: {e}", dir.display()));
    dir.to_path_buf()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kubelet_expansion_and_quantities() {
        let env: BTreeMap<String, String> = [("POD_IP".to_string(), "10.0.0.2".to_string())].into();
        assert_eq!(expand("tcp/$(POD_IP):7448", &env), "tcp/10.0.0.2:7448");
        assert_eq!(
            expand("$$(POD_IP) $(NOPE) ${X}", &env),
            "$(POD_IP) $(NOPE) ${X}"
        );
        assert_eq!(quantity_bytes("512Mi"), 512 << 20);
        assert_eq!(quantity_bytes("2Gi"), 2 << 30);
    }
}
