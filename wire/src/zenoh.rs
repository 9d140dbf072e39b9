//! [`ZenohSettings`]: how every joyra process renders its zenoh configuration.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Whether a zenoh session is a peer or a router (or a client of one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Peer to peer over the explicit endpoints (the default; local mode and small clusters).
    #[default]
    Peer,
    /// A router other sessions connect to (a cluster's coordinator may be one).
    Router,
    /// A client of a router (workers in a routed cluster).
    Client,
}

/// The zenoh settings every joyra process renders into a zenoh JSON5 configuration.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSettings {
    /// Peer, router or client.
    #[serde(default)]
    pub mode: ZenohMode,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    #[serde(default)]
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `tcp/coordinator:7447`.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Multicast scouting (off by default: explicit endpoints only).
    #[serde(default)]
    pub multicast_scouting: bool,
    /// The transport lease in milliseconds: a hung peer is declared lost after about this
    /// long (zenoh's default is 10 000; joyra's 2 000).
    #[serde(default = "default_lease_ms")]
    pub lease_ms: u64,
    /// A zenoh JSON5 configuration file the settings above are laid over (TLS
    /// certificates, access control); `None`: plain zenoh, for a single machine.
    #[serde(default)]
    pub config_file: Option<PathBuf>,
}

fn default_lease_ms() -> u64 {
    2000
}

impl Default for ZenohSettings {
    fn default() -> Self {
        ZenohSettings {
            mode: ZenohMode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            lease_ms: default_lease_ms(),
            config_file: None,
        }
    }
}

impl ZenohSettings {
    /// Renders the settings as a zenoh JSON5 configuration (`zenoh::Config::from_json5`).
    /// Multicast scouting is off unless asked for. Gossip is on with multicast, and for a
    /// peer that listens ([`ZenohSettings::gossips`]): peers that connect to one coordinator
    /// learn each other's listeners from it and connect directly, so a group spread over hosts
    /// meets without a router and its gradients are not relayed. An empty `listen` means no
    /// listener at all (an embedded, local-only session, or one that only connects out).
    pub fn to_json5(&self) -> String {
        let mode = match self.mode {
            ZenohMode::Peer => "peer",
            ZenohMode::Router => "router",
            ZenohMode::Client => "client",
        };
        let list = |v: &[String]| serde_json::Value::from(v.to_vec()).to_string();
        let mut cfg = format!(
            "{{ mode: \"{mode}\", connect: {{ endpoints: {} }}, scouting: {{ multicast: {{ enabled: {} }}, gossip: {{ enabled: {} }} }}, transport: {{ link: {{ tx: {{ lease: {} }} }} }}",
            list(&self.connect),
            self.multicast_scouting,
            self.gossips(),
            self.lease_ms.max(100),
        );
        cfg.push_str(&format!(
            ", listen: {{ endpoints: {} }} }}",
            list(&self.listen)
        ));
        cfg
    }

    /// Whether the session gossips: with multicast scouting, or as a listening peer (only a
    /// session others can reach is worth telling about; one that only connects out stays
    /// on its listed endpoints).
    pub fn gossips(&self) -> bool {
        self.multicast_scouting || (self.mode == ZenohMode::Peer && !self.listen.is_empty())
    }
}
