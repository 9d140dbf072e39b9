//! How a joyra process's zenoh configuration is made: the process's flags
//! ([`ZenohSettings`]) laid over the zenoh JSON5 file of `--zenoh-config` when it names one
//! (TLS certificates, access control: `joyra keys cluster` writes them), else plain zenoh —
//! which authenticates no one and is for a single machine only, and says so in its log.

use joyra_wire::{ZenohMode, ZenohSettings};

/// The zenoh configuration `settings` describe, or why it cannot be made (naming the file).
pub fn zenoh_config(settings: &ZenohSettings) -> Result<zenoh::Config, String> {
    let Some(file) = &settings.config_file else {
        let endpoints: Vec<&String> = settings.listen.iter().chain(&settings.connect).collect();
        if !endpoints.is_empty() {
            tracing::warn!(
                ?endpoints,
                "plain zenoh (no --zenoh-config): no TLS, no authentication, no access \
                 control; for the local single-machine mode only (see docs/security.md)"
            );
        }
        let json = settings.to_json5();
        let mut cfg =
            zenoh::Config::from_json5(&json).map_err(|e| format!("zenoh config {json}: {e}"))?;
        joyra_worker::collective::zenoh::set_throughput(&mut cfg)?;
        return Ok(cfg);
    };
    let mut cfg = zenoh::Config::from_file(file)
        .map_err(|e| format!("--zenoh-config {}: {e}", file.display()))?;
    let mode = match settings.mode {
        ZenohMode::Peer => "peer",
        ZenohMode::Router => "router",
        ZenohMode::Client => "client",
    };
    let mut set = |key: &str, value: serde_json::Value| {
        cfg.insert_json5(key, &value.to_string())
            .map_err(|e| format!("--zenoh-config {}: setting {key}: {e}", file.display()))
    };
    set("mode", mode.into())?;
    if !settings.listen.is_empty() {
        set("listen/endpoints", settings.listen.clone().into())?;
    }
    if !settings.connect.is_empty() {
        set("connect/endpoints", settings.connect.clone().into())?;
    }
    set(
        "scouting/multicast/enabled",
        settings.multicast_scouting.into(),
    )?;
    // As without a file: a listening peer gossips, so peers behind one coordinator learn
    // each other's listeners and connect directly (on TLS too).
    set("scouting/gossip/enabled", settings.gossips().into())?;
    set("transport/link/tx/lease", settings.lease_ms.max(100).into())?;
    joyra_worker::collective::zenoh::set_throughput(&mut cfg)?;
    let plain: Vec<&String> = settings
        .listen
        .iter()
        .chain(&settings.connect)
        .filter(|e| e.starts_with("tcp/"))
        .collect();
    if !plain.is_empty() {
        tracing::warn!(
            ?plain,
            file = %file.display(),
            "plain tcp endpoints with a --zenoh-config: those links are not authenticated; use tls/"
        );
    }
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_file_is_laid_under_the_flags_and_a_bad_one_is_named() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let file = tmp.path().join("z.json5");
        std::fs::write(
            &file,
            "{ mode: \"client\", transport: { link: { tls: { enable_mtls: true } } } }",
        )
        .expect("write");
        let s = ZenohSettings {
            listen: vec!["tls/127.0.0.1:7447".into()],
            config_file: Some(file.clone()),
            ..Default::default()
        };
        let cfg = zenoh_config(&s).expect("config");
        let listen = cfg.get_json("listen/endpoints").expect("listen");
        assert!(listen.contains("tls/127.0.0.1:7447"), "{listen}");
        assert!(cfg.get_json("mode").expect("mode").contains("peer"));
        let gossip = cfg.get_json("scouting/gossip/enabled").expect("gossip");
        assert_eq!(
            gossip, "true",
            "a listening peer gossips with a config file too"
        );
        let mtls = cfg
            .get_json("transport/link/tls/enable_mtls")
            .expect("mtls");
        assert_eq!(mtls, "true");
        std::fs::write(&file, "{ mode: ").expect("write");
        let why = zenoh_config(&s).unwrap_err();
        assert!(
            why.starts_with(&format!("--zenoh-config {}", file.display())),
            "{why}"
        );
    }
}
