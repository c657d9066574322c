//! `cell-bridge`: its endpoints, TLS files and who may do what.

use serde::{Deserialize, Serialize};

/// `cell-bridge`: the cell's non-real-time face on a zenoh network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeSection {
    /// zenoh endpoints the bridge listens on. `local` is this user's
    /// owner-only Unix socket of the cell (`remote::local_socket`), which no
    /// other user of the host reaches; `tcp/` on loopback only with
    /// `loopback_tcp`; any other address needs `tls/` and the `tls_*` files.
    pub listen: Vec<String>,
    /// Accept plain `tcp/` endpoints on loopback, which every user of this
    /// host can reach (watch, abort and disable; control too with
    /// `allow_control`).
    #[serde(default)]
    pub loopback_tcp: bool,
    /// Other bridges or zenoh routers to join, for a fleet on one network.
    pub connect: Vec<String>,
    /// Allow the commands that move the robot (run, switch, enable) and the
    /// clock change over the network. Status, job reports, abort and
    /// disable are always allowed.
    pub allow_control: bool,
    /// How often the status is published [Hz] (also on every change of state).
    pub status_hz: f64,
    /// TLS with client certificates (mutual TLS) for `tls/` endpoints: the
    /// certificate authority both sides trust, and the bridge's own
    /// certificate and key (PEM files; relative to the config file).
    pub tls_root_ca: String,
    pub tls_certificate: String,
    pub tls_private_key: String,
    /// Further endpoints, each with its own privilege (`[[bridge.access]]`).
    #[serde(default)]
    pub access: Vec<AccessRule>,
}

/// What a bridge client may ask of the cell. Each level includes the ones
/// before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Privilege {
    /// Status, job reports, the state and faults, every relayed channel.
    Watch,
    /// Also abort and disable.
    Stop,
    /// Also run, switch, enable and clock: what moves the robot.
    Control,
}

impl Privilege {
    pub fn name(self) -> &'static str {
        match self {
            Privilege::Watch => "watch",
            Privilege::Stop => "stop",
            Privilege::Control => "control",
        }
    }
}

/// One more endpoint of the bridge and what its clients may do. The
/// endpoint is the identity: who can reach a Unix socket is who its file
/// mode lets in (`who`); who gets through a `tls/` endpoint is who holds a
/// certificate its CA signed (`tls_root_ca`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccessRule {
    /// A `unixsock-stream/` path, a `tls/` address, or loopback `tcp/` with
    /// `bridge.loopback_tcp`; not one of `bridge.listen`.
    pub listen: String,
    /// What its clients may do: `watch`, `stop` or `control`.
    pub may: Privilege,
    /// For a Unix socket, who may connect: `owner` (the default),
    /// `group:NAME` (the socket's group, mode 0660) or `anyone` (0666).
    #[serde(default)]
    pub who: String,
    /// For `tls/`: the CA whose client certificates this endpoint accepts
    /// (default: `bridge.tls_root_ca`).
    #[serde(default)]
    pub tls_root_ca: String,
}

/// Who may connect to a bridge's Unix socket.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SocketUsers {
    Owner,
    Group(String),
    Anyone,
}

impl AccessRule {
    /// `who` as a value, or why it is not one.
    pub fn socket_users(&self) -> Result<SocketUsers, &'static str> {
        match self.who.as_str() {
            "" | "owner" => Ok(SocketUsers::Owner),
            "anyone" => Ok(SocketUsers::Anyone),
            w => match w.strip_prefix("group:") {
                Some(g) if !g.is_empty() => Ok(SocketUsers::Group(g.to_string())),
                _ => Err("is not owner, group:NAME or anyone"),
            },
        }
    }
}

impl BridgeSection {
    /// The (CA, certificate, key) file names a TLS session uses, with `ca`
    /// in place of `tls_root_ca` when given; `None` unless all three are set.
    pub fn tls_names<'a>(&'a self, ca: &'a str) -> Option<[&'a str; 3]> {
        let ca = if ca.is_empty() { &self.tls_root_ca } else { ca };
        let names = [ca, &self.tls_certificate, &self.tls_private_key];
        names.iter().all(|f| !f.is_empty()).then_some(names)
    }

    /// What clients of `listen` may do: stop, or control with `allow_control`.
    pub fn listen_may(&self) -> Privilege {
        if self.allow_control {
            Privilege::Control
        } else {
            Privilege::Stop
        }
    }

    /// Whether `tls_*` are all given.
    pub fn has_tls(&self) -> bool {
        self.tls_names("").is_some()
    }
}

/// What is wrong with a zenoh endpoint a bridge would listen on, if
/// anything: `local` and absolute `unixsock-stream/` paths are fine; `tcp/`
/// must be loopback and allowed by `loopback_tcp`; `tls/` needs TLS
/// configured.
pub fn listen_problem(endpoint: &str, has_tls: bool, loopback_tcp: bool) -> Option<&'static str> {
    if endpoint == "local" {
        return None;
    }
    let Some((proto, address)) = endpoint.split_once('/') else {
        return Some("is not a zenoh endpoint such as local or tls/0.0.0.0:7447");
    };
    if proto == "unixsock-stream" {
        return if address.starts_with('/') {
            None
        } else {
            Some("needs an absolute socket path (unixsock-stream//run/cell/bridge.sock)")
        };
    }
    let Some((host, port)) = address.rsplit_once(':') else {
        return Some("has no port (tls/0.0.0.0:7447)");
    };
    if port.parse::<u16>().is_err() {
        return Some("has no valid port (tls/0.0.0.0:7447)");
    }
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let loopback = host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback());
    match proto {
        "tcp" if loopback && loopback_tcp => None,
        "tcp" if loopback => Some(
            "is reachable by every user of this host: use \"local\" (an owner-only Unix socket), \
             tls/ with client certificates, or set bridge.loopback_tcp = true to accept that",
        ),
        "tls" if has_tls => None,
        "tls" => Some(
            "needs bridge.tls_root_ca, tls_certificate and tls_private_key: a TLS bridge \
             accepts only clients with a certificate",
        ),
        "tcp" => Some(
            "is not loopback: a bridge on another address must use tls/ with client certificates \
             (bridge.tls_root_ca, tls_certificate, tls_private_key)",
        ),
        _ => Some("has a protocol the bridge does not offer (local, unixsock-stream, tcp or tls)"),
    }
}
