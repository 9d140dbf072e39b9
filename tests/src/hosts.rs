//! Simulated hosts: each a Linux network namespace with its own address on a veth link to a
//! bridge (in a switch namespace of its own), and its own tmpfs for `/dev/shm`; every
//! process started on it runs in its own mount and UTS namespaces where the host's tmpfs is
//! `/dev/shm` and the host's directory is `/tmp/iceoryx2` (bind mounts: the processes of one
//! host share them, those of other hosts cannot see them), with the host's name and working
//! directory. So iceoryx2 cannot cross hosts by accident, zenoh must go over the host's
//! address, and nothing but the namespaces is shared between hosts and the machine: the
//! file system under the test's directory stands for shared storage (the job's data and
//! checkpoints), as a cluster's network file system would.
//!
//! [`Hosts`] creates them, starts processes inside, and always removes both (on drop, also
//! when a test fails or panics; a killed test takes its processes along, by their parent-death
//! signal): every process it started is killed and waited for, then the
//! namespaces are deleted (their links go with them) and the tmpfs unmounted. Namespaces and
//! mounts a killed test run left behind (named `jt-<pid>-…` for a process that is gone) are
//! removed on the next start.
//! Creating namespaces needs root and iproute2 (`ip`, `unshare`, `mount`); when that fails,
//! [`Hosts::new`] panics saying which command failed and why: a host test never skips.

use std::net::Ipv4Addr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// The size limit of each host's private `/dev/shm` (tmpfs pages are used only when
/// written; iceoryx2's segments are sparse files larger than what they hold).
pub const SHM_SIZE: &str = "2g";

/// Where iceoryx2 keeps its node and service files (made private per host).
const ICEORYX2_ROOT: &str = "/tmp/iceoryx2";

/// Hosts started by this process so far (part of each set's namespace names and subnet).
static SETS: AtomicU32 = AtomicU32::new(0);

/// One simulated host.
#[derive(Debug, Clone)]
pub struct Host {
    /// Its host name (`h0`, `h1`, …), also the `--host` its workers report.
    pub name: String,
    /// Its network namespace.
    pub netns: String,
    /// Its address on the hosts' link (a /24 private to the set).
    pub addr: Ipv4Addr,
    /// Its directory: `work/` (processes' working directory) and `iceoryx2/`.
    pub dir: PathBuf,
}

/// A process started on a host.
struct Proc {
    label: String,
    child: Child,
}

/// A set of simulated hosts on one bridge, and the processes started on them.
pub struct Hosts {
    prefix: String,
    switch: String,
    hosts: Vec<Host>,
    procs: Vec<Proc>,
    labels: Vec<String>,
    namespaces: Vec<String>,
    mounts: Vec<PathBuf>,
    dir: tempfile::TempDir,
}

/// Runs a setup command; the error names it and says what it printed.
fn sh(program: &str, args: &[&str]) -> Result<(), String> {
    let out = Command::new(program)
        .args(args)
        .output()
        .map_err(|e| format!("cannot run `{program} {}`: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`{program} {}` failed ({}): {}",
            args.join(" "),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// True when `name` is `jt-<pid>-…` of a process that is gone.
fn stale(name: &str) -> bool {
    name.strip_prefix("jt-")
        .and_then(|r| r.split('-').next())
        .and_then(|p| p.parse::<u32>().ok())
        .is_some_and(|pid| !Path::new(&format!("/proc/{pid}")).exists())
}

/// Unmounts the hosts' tmpfs mounts of test processes that are gone.
fn remove_stale_mounts() {
    let tmp = std::env::temp_dir();
    let Ok(mounts) = std::fs::read_to_string("/proc/mounts") else {
        return;
    };
    for line in mounts.lines() {
        let Some(point) = line.split(' ').nth(1) else {
            continue;
        };
        let Ok(rest) = Path::new(point).strip_prefix(&tmp) else {
            continue;
        };
        let top = rest.iter().next().and_then(|c| c.to_str()).unwrap_or("");
        if stale(top) {
            let _ = sh("umount", &["-l", point]);
        }
    }
}

/// Deletes the namespaces (`jt-<pid>-…`) of test processes that are gone.
fn remove_stale_namespaces() {
    let Ok(entries) = std::fs::read_dir("/run/netns") else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if stale(&name) {
            let _ = sh("ip", &["netns", "del", &name]);
        }
    }
}

impl Hosts {
    /// Creates `n` hosts for the test `test`; panics, saying why, if the machine cannot
    /// (not root, no iproute2, no namespaces): a host test must fail, not skip.
    pub fn new(test: &str, n: usize) -> Hosts {
        match Self::try_new(test, n) {
            Ok(h) => h,
            Err(e) => panic!(
                "cannot create {n} simulated hosts for {test}: {e}\n\
                 The host tests need root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and iproute2 \
                 (`apt-get install -y iproute2`; .ci/run installs it)."
            ),
        }
    }

    /// [`new`](Self::new) that returns why it failed instead of panicking.
    pub fn try_new(test: &str, n: usize) -> Result<Hosts, String> {
        remove_stale_namespaces();
        remove_stale_mounts();
        let set = SETS.fetch_add(1, Ordering::Relaxed);
        let prefix = format!("jt-{}-{set}", std::process::id());
        let dir = tempfile::Builder::new()
            .prefix(&format!("{prefix}-{test}-"))
            .tempdir()
            .map_err(|e| format!("temporary directory: {e}"))?;
        std::fs::create_dir_all(ICEORYX2_ROOT).map_err(|e| format!("{ICEORYX2_ROOT}: {e}"))?;
        let mut me = Hosts {
            switch: format!("{prefix}-sw"),
            prefix,
            hosts: Vec::new(),
            procs: Vec::new(),
            labels: Vec::new(),
            namespaces: Vec::new(),
            mounts: Vec::new(),
            dir,
        };
        // Each set gets its own /24 (namespaces isolate them anyway; distinct subnets keep
        // logs unambiguous).
        let subnet = (std::process::id().wrapping_mul(31).wrapping_add(set) % 250) as u8 + 1;
        let sw = me.switch.clone();
        sh("ip", &["netns", "add", &sw])?;
        me.namespaces.push(sw.clone());
        sh("ip", &["-n", &sw, "link", "add", "br0", "type", "bridge"])?;
        sh("ip", &["-n", &sw, "link", "set", "br0", "up"])?;
        for i in 0..n {
            let name = format!("h{i}");
            let netns = format!("{}-{name}", me.prefix);
            let addr = Ipv4Addr::new(10, 77, subnet, i as u8 + 1);
            sh("ip", &["netns", "add", &netns])?;
            me.namespaces.push(netns.clone());
            let port = format!("p{i}");
            sh(
                "ip",
                &[
                    "link", "add", "eth0", "netns", &netns, "type", "veth", "peer", "name", &port,
                    "netns", &sw,
                ],
            )?;
            sh("ip", &["-n", &sw, "link", "set", &port, "master", "br0"])?;
            sh("ip", &["-n", &sw, "link", "set", &port, "up"])?;
            let cidr = format!("{addr}/24");
            sh("ip", &["-n", &netns, "addr", "add", &cidr, "dev", "eth0"])?;
            sh("ip", &["-n", &netns, "link", "set", "eth0", "up"])?;
            sh("ip", &["-n", &netns, "link", "set", "lo", "up"])?;
            let hdir = me.dir.path().join(&name);
            for sub in ["work", "iceoryx2", "shm"] {
                std::fs::create_dir_all(hdir.join(sub))
                    .map_err(|e| format!("{}: {e}", hdir.join(sub).display()))?;
            }
            let shm = hdir.join("shm");
            let shm_str = shm.to_str().ok_or("a non-UTF-8 temporary directory")?;
            let opts = format!("size={SHM_SIZE},mode=1777");
            sh("mount", &["-t", "tmpfs", "-o", &opts, "joyra-shm", shm_str])?;
            me.mounts.push(shm);
            me.hosts.push(Host {
                name,
                netns,
                addr,
                dir: hdir,
            });
        }
        // Prove the wrapper works before a test relies on it: a private /dev/shm per host.
        for i in 0..n {
            let probe = format!("joyra-probe-{}", me.hosts[i].name);
            let script = format!("touch /dev/shm/{probe} && ls /dev/shm");
            let out = me
                .command(i, Path::new("sh"), &["-c", &script])
                .output()
                .map_err(|e| format!("run a probe on {}: {e}", me.hosts[i].name))?;
            let listed = String::from_utf8_lossy(&out.stdout).trim().to_string();
            if !out.status.success() || listed != probe {
                return Err(format!(
                    "the host wrapper on {} did not give a private /dev/shm (status {}, saw \
                     {listed:?}): {}",
                    me.hosts[i].name,
                    out.status,
                    String::from_utf8_lossy(&out.stderr).trim()
                ));
            }
        }
        Ok(me)
    }

    /// Host `i`.
    pub fn host(&self, i: usize) -> &Host {
        &self.hosts[i]
    }

    /// The number of hosts.
    pub fn len(&self) -> usize {
        self.hosts.len()
    }

    /// True when there is no host.
    pub fn is_empty(&self) -> bool {
        self.hosts.is_empty()
    }

    /// The set's directory (shared storage: processes' logs `<label>.log`, job files).
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// A command that runs `program ARGS` on host `i`: in its network namespace, with the
    /// host's `/dev/shm` and `/tmp/iceoryx2`, its host name, in its working directory.
    pub fn command(&self, i: usize, program: &Path, args: &[&str]) -> Command {
        let h = &self.hosts[i];
        let script = format!(
            "set -e; mount --bind \"$JOYRA_HOST_DIR/shm\" /dev/shm; \
             mount --bind \"$JOYRA_HOST_DIR/iceoryx2\" {ICEORYX2_ROOT}; \
             hostname \"$JOYRA_HOST_NAME\"; cd \"$JOYRA_HOST_DIR/work\"; exec \"$@\""
        );
        // The process dies with the test (pdeathsig) even when the test is killed.
        let mut c = Command::new("setpriv");
        c.args(["--pdeathsig", "KILL", "ip", "netns", "exec", &h.netns])
            .args(["unshare", "--mount", "--uts", "--propagation", "private"])
            .args(["sh", "-c", &script, "joyra-host"])
            .arg(program)
            .args(args)
            .env("JOYRA_HOST_DIR", &h.dir)
            .env("JOYRA_HOST_NAME", &h.name)
            .env("HOSTNAME", &h.name)
            .env("NO_COLOR", "1");
        c
    }

    /// Starts `program ARGS` on host `i` labelled `label`, stderr to `<label>.log` in
    /// [`dir`](Self::dir), `RUST_LOG=info`.
    pub fn spawn(&mut self, i: usize, label: &str, program: &Path, args: &[&str]) {
        let path = self.dir().join(format!("{label}.log"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .unwrap_or_else(|e| panic!("log file {}: {e}", path.display()));
        let child = self
            .command(i, program, args)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("start {label} on {}: {e}", self.hosts[i].name));
        self.procs.push(Proc {
            label: label.to_string(),
            child,
        });
        if !self.labels.iter().any(|l| l == label) {
            self.labels.push(label.to_string());
        }
    }

    /// Starts a prepared command `cmd` (one that enters host `i`'s namespaces itself, e.g.
    /// [`crate::pods`]' wrapper) labelled `label`, stdout and stderr to `<label>.log` in
    /// [`dir`](Self::dir); it is killed and waited for like [`spawn`](Self::spawn)'s.
    pub fn spawn_command(&mut self, i: usize, label: &str, mut cmd: Command) {
        let path = self.dir().join(format!("{label}.log"));
        let open = || {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .unwrap_or_else(|e| panic!("log file {}: {e}", path.display()))
        };
        let child = cmd
            .stdout(open())
            .stderr(open())
            .spawn()
            .unwrap_or_else(|e| panic!("start {label} on {}: {e}", self.hosts[i].name));
        self.procs.push(Proc {
            label: label.to_string(),
            child,
        });
        if !self.labels.iter().any(|l| l == label) {
            self.labels.push(label.to_string());
        }
    }

    /// Runs `program ARGS` on host `i` to its end.
    pub fn output(&self, i: usize, program: &Path, args: &[&str]) -> Output {
        self.command(i, program, args)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap_or_else(|e| panic!("run {} on {}: {e}", program.display(), self.hosts[i].name))
    }

    fn proc(&mut self, label: &str) -> &mut Proc {
        self.procs
            .iter_mut()
            .find(|p| p.label == label)
            .unwrap_or_else(|| panic!("no running process labelled {label}"))
    }

    /// The process id of the process labelled `label`.
    pub fn pid(&mut self, label: &str) -> u32 {
        self.proc(label).child.id()
    }

    /// kill −9 of the process labelled `label`, and waits for it.
    pub fn kill(&mut self, label: &str) {
        let p = self.proc(label);
        let _ = p.child.kill();
        let _ = p.child.wait();
        self.procs.retain(|p| p.label != label);
    }

    /// Sends `signal` (`TERM`, `STOP`, …) to the process labelled `label`.
    pub fn signal(&mut self, label: &str, signal: &str) {
        let pid = self.pid(label).to_string();
        let sig = format!("-{signal}");
        sh("kill", &[&sig, &pid]).unwrap_or_else(|e| panic!("signal {label}: {e}"));
    }

    /// Waits at most `limit` for the process labelled `label` to exit; its status, or
    /// `None` if it still runs.
    pub fn wait_exit(&mut self, label: &str, limit: Duration) -> Option<ExitStatus> {
        let start = Instant::now();
        loop {
            let p = self.proc(label);
            if let Ok(Some(status)) = p.child.try_wait() {
                self.procs.retain(|p| p.label != label);
                return Some(status);
            }
            if start.elapsed() > limit {
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Takes host `i`'s link down (`up = false`) or up again.
    pub fn set_link(&self, i: usize, up: bool) {
        let state = if up { "up" } else { "down" };
        sh(
            "ip",
            &["-n", &self.hosts[i].netns, "link", "set", "eth0", state],
        )
        .unwrap_or_else(|e| panic!("link of {}: {e}", self.hosts[i].name));
    }

    /// Limits the rate host `i` sends at on its link (`tc qdisc … tbf`, e.g. `rate` =
    /// `"16mbit"`): a slow host. Its traffic beyond the token bucket queues, up to 400 ms.
    pub fn limit_rate(&self, i: usize, rate: &str) {
        let args = [
            "-n",
            &self.hosts[i].netns,
            "qdisc",
            "replace",
            "dev",
            "eth0",
            "root",
            "tbf",
            "rate",
            rate,
            "burst",
            "32kbit",
            "latency",
            "400ms",
        ];
        sh("tc", &args).unwrap_or_else(|e| panic!("rate limit of {}: {e}", self.hosts[i].name));
    }

    /// Bytes host `i` has received on its link so far (the kernel's count for `eth0`).
    pub fn rx_bytes(&self, i: usize) -> u64 {
        let out = Command::new("ip")
            .args(["netns", "exec", &self.hosts[i].netns])
            .args(["cat", "/sys/class/net/eth0/statistics/rx_bytes"])
            .output()
            .unwrap_or_else(|e| panic!("read rx_bytes of {}: {e}", self.hosts[i].name));
        String::from_utf8_lossy(&out.stdout)
            .trim()
            .parse()
            .unwrap_or_else(|e| panic!("rx_bytes of {}: {e}", self.hosts[i].name))
    }

    /// What the process labelled `label` wrote to its stderr so far.
    pub fn log(&self, label: &str) -> String {
        std::fs::read_to_string(self.dir().join(format!("{label}.log"))).unwrap_or_default()
    }

    /// Prints the last `lines` lines of every process's log (for a failing test's output).
    pub fn dump_logs(&self, lines: usize) {
        for label in &self.labels {
            let text = self.log(label);
            let tail: Vec<&str> = text.lines().rev().take(lines).collect();
            eprintln!("---- {label} (last {lines} lines) ----");
            for l in tail.iter().rev() {
                eprintln!("{l}");
            }
        }
    }

    /// The namespaces' common prefix (`jt-<pid>-<set>`).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for p in &mut self.procs {
            let _ = p.child.kill();
            let _ = p.child.wait();
        }
        for ns in self.namespaces.iter().rev() {
            if let Err(e) = sh("ip", &["netns", "del", ns]) {
                eprintln!("cleaning up simulated hosts: {e}");
            }
        }
        for m in &self.mounts {
            if let Err(e) = sh("umount", &["-l", &m.to_string_lossy()]) {
                eprintln!("cleaning up simulated hosts: {e}");
            }
        }
    }
}
