//! `joyra keys cluster --out DIR`: a cluster's certificate authority, a certificate for each
//! identity (the coordinator, workers, clients, admins, robots; ECDSA P-256, made with
//! rcgen) and, for each identity, a zenoh JSON5 file to pass as `--zenoh-config`: mutual TLS
//! with the cluster CA, no plain listener, and access control by certificate common name.
//!
//! The access control (zenoh's `access_control`, subjects by `cert_common_names`):
//! - the coordinator refuses everything not allowed: workers may declare worker liveliness,
//!   their control queryables, put events and run collectives; client `U` may query only
//!   `<ns>/coordinator/api/U` (so the API knows who asks) and see the coordinator's token;
//! - every identity may ask `<ns>/health/*` (`joyra health`, the probes);
//! - a worker refuses a control command from anyone but the coordinator;
//! - a robot refuses a notice from anyone but the coordinator and the admins.

use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use serde_json::{json, Value};

/// The CA's common name.
pub const CA_NAME: &str = "joyra cluster CA";
/// The coordinator's common name.
pub const COORDINATOR: &str = "coordinator";

/// `joyra keys cluster` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ClusterArgs {
    /// Directory for the CA, certificates, keys and zenoh configs (refuses a non-empty one).
    #[arg(long)]
    pub out: PathBuf,
    /// The key namespace the access control is written for.
    #[arg(long, default_value = "joyra")]
    pub namespace: String,
    /// A host name or address the certificates are valid for (repeatable; the name a
    /// connecting process dials). Default: localhost and 127.0.0.1.
    #[arg(long = "host", value_name = "NAME")]
    pub hosts: Vec<String>,
    /// A worker identity (repeatable). Default: one, `worker`.
    #[arg(long = "worker", value_name = "NAME")]
    pub workers: Vec<String>,
    /// A client identity, the user name `joyra job submit --user` acts as (repeatable).
    /// Default: one, `client`.
    #[arg(long = "client", value_name = "NAME")]
    pub clients: Vec<String>,
    /// An admin client identity (repeatable): may also send robot notices; pass the same
    /// names to `joyra coordinator --admin` to let them cancel and read every job.
    #[arg(long = "admin", value_name = "NAME")]
    pub admins: Vec<String>,
    /// A robot identity (repeatable); its name is the robot's `--name`.
    #[arg(long = "robot", value_name = "NAME")]
    pub robots: Vec<String>,
}

/// Who is who in a cluster.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identities {
    /// The key namespace.
    pub namespace: String,
    /// Worker names.
    pub workers: Vec<String>,
    /// Client names (admins not included).
    pub clients: Vec<String>,
    /// Admin names.
    pub admins: Vec<String>,
    /// Robot names.
    pub robots: Vec<String>,
}

impl Identities {
    fn all(&self) -> Vec<String> {
        let mut v = vec![COORDINATOR.to_string()];
        for list in [&self.workers, &self.clients, &self.admins, &self.robots] {
            v.extend(list.iter().cloned());
        }
        v
    }

    fn check(&self) -> Result<(), String> {
        let all = self.all();
        for (i, n) in all.iter().enumerate() {
            if n.is_empty()
                || !n
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
            {
                return Err(format!(
                    "identity {n:?}: use letters, digits, '-', '_' or '.' (it becomes a key chunk and a file name)"
                ));
            }
            if all[..i].contains(n) {
                return Err(format!(
                    "identity {n:?} is named twice (each name is one certificate)"
                ));
            }
        }
        Ok(())
    }
}

/// What `write_cluster` wrote.
#[derive(Debug, Clone)]
pub struct ClusterFiles {
    /// The CA certificate.
    pub ca: PathBuf,
    /// Each identity's zenoh config, by name.
    pub configs: Vec<(String, PathBuf)>,
}

fn write_secret(path: &Path, text: &str) -> Result<(), String> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    f.write_all(text.as_bytes())
        .map_err(|e| format!("{}: {e}", path.display()))
}

fn write_public(path: &Path, text: &str) -> Result<(), String> {
    std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))
}

/// Runs `joyra keys cluster`.
pub fn run(args: &ClusterArgs) -> Result<ClusterFiles, String> {
    let or = |v: &[String], d: &str| -> Vec<String> {
        if v.is_empty() {
            vec![d.to_string()]
        } else {
            v.to_vec()
        }
    };
    let ids = Identities {
        namespace: args.namespace.trim_end_matches('/').to_string(),
        workers: or(&args.workers, "worker"),
        clients: or(&args.clients, "client"),
        admins: args.admins.clone(),
        robots: args.robots.clone(),
    };
    let hosts = if args.hosts.is_empty() {
        vec!["localhost".to_string(), "127.0.0.1".to_string()]
    } else {
        args.hosts.clone()
    };
    write_cluster(&args.out, &ids, &hosts)
}

/// Writes the CA, a certificate and key per identity and a zenoh config per identity.
pub fn write_cluster(
    out: &Path,
    ids: &Identities,
    hosts: &[String],
) -> Result<ClusterFiles, String> {
    ids.check()?;
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let out = out
        .canonicalize()
        .map_err(|e| format!("{}: {e}", out.display()))?;
    if std::fs::read_dir(&out)
        .map_err(|e| format!("{}: {e}", out.display()))?
        .next()
        .is_some()
    {
        return Err(format!(
            "{}: not empty; refusing to overwrite a cluster's keys (use a new directory)",
            out.display()
        ));
    }
    fn fail(what: &str) -> impl FnOnce(rcgen::Error) -> String + '_ {
        move |e| format!("{what}: {e}")
    }
    let ca_key = KeyPair::generate().map_err(fail("CA key"))?;
    let mut ca = CertificateParams::new(Vec::<String>::new()).map_err(fail("CA"))?;
    ca.distinguished_name.push(DnType::CommonName, CA_NAME);
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let ca_cert = ca.self_signed(&ca_key).map_err(fail("CA certificate"))?;
    let ca_path = out.join("ca.pem");
    write_public(&ca_path, &ca_cert.pem())?;
    write_secret(&out.join("ca.key"), &ca_key.serialize_pem())?;
    let issuer = Issuer::new(ca, ca_key);
    let mut configs = Vec::new();
    for name in ids.all() {
        let key = KeyPair::generate().map_err(fail(&name))?;
        let mut p = CertificateParams::new(hosts.to_vec()).map_err(fail(&name))?;
        p.distinguished_name.push(DnType::CommonName, name.as_str());
        p.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        let cert = p.signed_by(&key, &issuer).map_err(fail(&name))?;
        let (cert_path, key_path) = (
            out.join(format!("{name}.pem")),
            out.join(format!("{name}.key")),
        );
        write_public(&cert_path, &cert.pem())?;
        write_secret(&key_path, &key.serialize_pem())?;
        let cfg = zenoh_config(ids, &name, &ca_path, &cert_path, &key_path);
        let cfg_path = out.join(format!("{name}.json5"));
        let text = serde_json::to_string_pretty(&cfg).map_err(|e| e.to_string())?;
        write_public(&cfg_path, &text)?;
        configs.push((name, cfg_path));
    }
    Ok(ClusterFiles {
        ca: ca_path,
        configs,
    })
}

fn rule(id: &str, flow: &str, permission: &str, messages: &[&str], keys: &[String]) -> Value {
    json!({ "id": id, "flows": [flow], "permission": permission, "messages": messages, "key_exprs": keys })
}

fn subject(id: &str, names: &[String]) -> Value {
    json!({ "id": id, "cert_common_names": names })
}

fn policy(rules: &[&str], subjects: &[&str]) -> Value {
    json!({ "rules": rules, "subjects": subjects })
}

/// The access control of identity `name`'s own zenoh node.
fn access_control(ids: &Identities, name: &str) -> Value {
    let ns = &ids.namespace;
    let k = |s: &str| format!("{ns}/{s}");
    let everyone_but_coordinator: Vec<String> =
        ids.all().into_iter().filter(|n| n != COORDINATOR).collect();
    let users: Vec<String> = ids.clients.iter().chain(&ids.admins).cloned().collect();
    const ALL: &[&str] = &[
        "put",
        "delete",
        "declare_subscriber",
        "query",
        "declare_queryable",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ];
    if name == COORDINATOR {
        let mut rules = vec![
            rule(
                "w-events",
                "ingress",
                "allow",
                &["put"],
                &[k("coordinator/events")],
            ),
            rule(
                "w-token",
                "ingress",
                "allow",
                &["liveliness_token"],
                &[k("live/worker/*")],
            ),
            rule(
                "w-control",
                "ingress",
                "allow",
                &["declare_queryable", "reply"],
                &[k("worker/*/control")],
            ),
            rule(
                "w-watch",
                "ingress",
                "allow",
                &["declare_liveliness_subscriber", "liveliness_query"],
                &[k("live/**")],
            ),
            rule(
                "w-collective",
                "ingress",
                "allow",
                ALL,
                &[k("collective/**")],
            ),
            rule(
                "w-out-control",
                "egress",
                "allow",
                &["query"],
                &[k("worker/*/control")],
            ),
            rule(
                "w-out-events",
                "egress",
                "allow",
                &["declare_subscriber"],
                &[k("coordinator/events")],
            ),
            rule(
                "w-out-live",
                "egress",
                "allow",
                &[
                    "liveliness_token",
                    "declare_liveliness_subscriber",
                    "liveliness_query",
                    "reply",
                ],
                &[k("live/**")],
            ),
            rule(
                "w-out-collective",
                "egress",
                "allow",
                ALL,
                &[k("collective/**")],
            ),
            rule(
                "c-watch",
                "ingress",
                "allow",
                &["declare_liveliness_subscriber", "liveliness_query"],
                &[k("live/coordinator")],
            ),
            rule(
                "c-out",
                "egress",
                "allow",
                &["declare_queryable", "reply"],
                &[k("coordinator/api/**")],
            ),
            rule(
                "c-out-live",
                "egress",
                "allow",
                &["liveliness_token", "reply"],
                &[k("live/coordinator")],
            ),
        ];
        let mut subjects = vec![subject("workers", &ids.workers), subject("users", &users)];
        let mut policies = vec![
            policy(
                &[
                    "w-events",
                    "w-token",
                    "w-control",
                    "w-watch",
                    "w-collective",
                    "w-out-control",
                    "w-out-events",
                    "w-out-live",
                    "w-out-collective",
                ],
                &["workers"],
            ),
            policy(&["c-watch", "c-out", "c-out-live"], &["users"]),
        ];
        // Health probes (`joyra health`, any identity, the coordinator's own included).
        rules.push(rule(
            "h-query",
            "ingress",
            "allow",
            &["query"],
            &[k("health/**")],
        ));
        rules.push(rule(
            "h-out",
            "egress",
            "allow",
            &["declare_queryable", "reply"],
            &[k("health/**")],
        ));
        subjects.push(subject("everyone", &ids.all()));
        policies.push(policy(&["h-query", "h-out"], &["everyone"]));
        for (i, u) in users.iter().enumerate() {
            let (r, s) = (format!("api-{i}"), format!("user-{i}"));
            rules.push(rule(
                &r,
                "ingress",
                "allow",
                &["query"],
                &[k(&format!("coordinator/api/{u}"))],
            ));
            subjects.push(subject(&s, std::slice::from_ref(u)));
            policies.push(policy(&[&r], &[&s]));
        }
        return json!({
            "enabled": true,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        });
    }
    if ids.robots.iter().any(|r| r == name) {
        let not_allowed: Vec<String> = everyone_but_coordinator
            .iter()
            .filter(|n| !ids.admins.contains(n))
            .cloned()
            .collect();
        return json!({
            "enabled": true,
            "default_permission": "allow",
            "rules": [rule("notices", "ingress", "deny", &["put", "delete"], &[k("robot/**")])],
            "subjects": [subject("not-admins", &not_allowed)],
            "policies": [policy(&["notices"], &["not-admins"])],
        });
    }
    // Workers, clients and admins: only the coordinator commands a worker.
    json!({
        "enabled": true,
        "default_permission": "allow",
        "rules": [rule("commands", "ingress", "deny", &["query"], &[k("worker/**")])],
        "subjects": [subject("not-coordinator", &everyone_but_coordinator)],
        "policies": [policy(&["commands"], &["not-coordinator"])],
    })
}

/// Identity `name`'s zenoh config: mutual TLS with the cluster CA, no listener unless the
/// process's flags give one, and its access control.
pub fn zenoh_config(ids: &Identities, name: &str, ca: &Path, cert: &Path, key: &Path) -> Value {
    let p = |p: &Path| p.display().to_string();
    json!({
        "listen": { "endpoints": [] },
        "transport": { "link": { "tls": {
            "root_ca_certificate": p(ca),
            "listen_certificate": p(cert),
            "listen_private_key": p(key),
            "connect_certificate": p(cert),
            "connect_private_key": p(key),
            "enable_mtls": true,
            "verify_name_on_connect": true,
        } } },
        "access_control": access_control(ids, name),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cluster_is_written_once_and_each_config_loads_in_zenoh() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let ids = Identities {
            namespace: "joyra".into(),
            workers: vec!["w0".into()],
            clients: vec!["alice".into()],
            admins: vec!["root".into()],
            robots: vec!["r1".into()],
        };
        let files = write_cluster(tmp.path(), &ids, &["localhost".into()]).expect("written");
        assert_eq!(files.configs.len(), 5);
        for (name, cfg) in &files.configs {
            zenoh::Config::from_file(cfg).unwrap_or_else(|e| panic!("{name}: {e}"));
            let key = tmp.path().join(format!("{name}.key"));
            let mode = std::os::unix::fs::PermissionsExt::mode(
                &std::fs::metadata(&key).expect("key").permissions(),
            );
            assert_eq!(mode & 0o077, 0, "{name}'s key is private");
        }
        let why = write_cluster(tmp.path(), &ids, &[]).unwrap_err();
        assert!(why.contains("not empty"), "{why}");
        let twice = Identities {
            clients: vec!["w0".into()],
            ..ids
        };
        let why = write_cluster(&tmp.path().join("b"), &twice, &[]).unwrap_err();
        assert!(why.contains("\"w0\" is named twice"), "{why}");
    }
}
