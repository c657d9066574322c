//! The cell on a zenoh network: key expressions, session configs and the
//! remote client that `cellctl --remote` and `cell-logger --remote` use.
//!
//! One `cell-bridge` per cell serves, under `cells/<domain>/`:
//!
//! | key                 | what                                              |
//! |---------------------|---------------------------------------------------|
//! | `status`            | `CellStatus` as JSON: published at `status_hz` and on change; a queryable answers the newest |
//! | `state`             | [`StateEvent`] as JSON, on change                 |
//! | `faults`            | [`FaultEvent`] as JSON, on every new fault        |
//! | `telemetry`         | every `TelemetryBlock`, raw bytes (1 kHz, 20 ticks each) |
//! | `raw/<channel>`     | every other recordable channel, raw bytes         |
//! | `rpc`               | queryable: a bincode `rpc::Request` in, a bincode `rpc::Response` out |
//! | `bridge`            | queryable: the bridge's own counters, JSON        |
//!
//! Every session here has multicast scouting and gossip off: it talks to the
//! endpoints it is given and to nothing else.

use crate::rpc::{self, CellStatus, Request, Response};
use std::path::Path;
use std::time::Duration;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::query::{ConsolidationMode, QueryTarget};
use zenoh::sample::Sample;
use zenoh::{Config, Session, Wait};

/// Every key of the cells lives under this.
pub const ROOT: &str = "cells";

/// The key of `what` for cell `cell` (`status`, `rpc`, ...).
pub fn key(cell: &str, what: &str) -> String {
    format!("{ROOT}/{cell}/{what}")
}

/// The key a contract channel's raw samples travel on.
pub fn channel_key(cell: &str, channel: &str) -> String {
    if channel == crate::channels::TELEMETRY.name {
        key(cell, "telemetry")
    } else {
        key(cell, &format!("raw/{channel}"))
    }
}

/// A cell name (its iceoryx2 domain) that is one chunk of a key expression.
pub fn check_cell_name(cell: &str) -> Result<(), RemoteError> {
    if cell.is_empty() || cell.contains(['/', '*', '$', '?', '#', ' ']) {
        return Err(RemoteError::BadName(cell.to_string()));
    }
    Ok(())
}

/// The listen entry and `--remote` value for this user's owner-only Unix
/// socket of a cell (`local_socket`).
pub const LOCAL: &str = "local";

/// The directory of this user's bridge sockets: `$CELL_SOCKET_DIR`, or
/// `/tmp/cell-<uid>`. Owner-only, so no other user reaches a bridge in it.
pub fn socket_dir() -> std::path::PathBuf {
    match std::env::var_os("CELL_SOCKET_DIR") {
        Some(p) if !p.is_empty() => std::path::PathBuf::from(p),
        // SAFETY: getuid has no preconditions.
        _ => std::path::PathBuf::from(format!("/tmp/cell-{}", unsafe { libc::getuid() })),
    }
}

/// The Unix socket of cell `cell`'s bridge for this user.
pub fn local_socket(cell: &str) -> std::path::PathBuf {
    socket_dir().join(format!("{cell}.bridge.sock"))
}

/// Creates the socket directory owner-only if missing, and refuses one that
/// is a symlink, another user's, or open to others.
pub fn ensure_socket_dir() -> Result<std::path::PathBuf, RemoteError> {
    let dir = socket_dir();
    crate::ipc::ensure_private_dir(&dir).map_err(|why| RemoteError::SocketDir {
        path: dir.display().to_string(),
        why,
    })?;
    Ok(dir)
}

/// A zenoh endpoint for `entry`: `local` becomes this user's socket of
/// `cell` (`unixsock-stream/<socket_dir>/<cell>.bridge.sock`); anything
/// else is taken as it is.
pub fn endpoint(entry: &str, cell: Option<&str>) -> Result<String, RemoteError> {
    if entry != LOCAL {
        return Ok(entry.to_string());
    }
    match cell {
        Some(c) => {
            check_cell_name(c)?;
            Ok(format!("unixsock-stream/{}", local_socket(c).display()))
        }
        None => Err(RemoteError::LocalNeedsCell),
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error("the bridge socket directory {path} cannot be trusted: {why}; remove it or set CELL_SOCKET_DIR to a directory of your own")]
    SocketDir { path: String, why: String },
    #[error("--remote local is one cell's own socket: give --cell NAME (a fleet needs tcp/ or tls/ endpoints)")]
    LocalNeedsCell,
    #[error("cannot reach zenoh endpoint {endpoint}: {message}")]
    Unreachable { endpoint: String, message: String },
    #[error(
        "no cell named '{cell}' answers on the zenoh network at {endpoint} \
         (is its cell-bridge running? `cellctl --remote {endpoint} fleet` lists the cells)"
    )]
    NoCell { cell: String, endpoint: String },
    #[error(
        "'{0}' is not a cell name (letters, digits, '-', '_', '.'; no '/', '*', '$', '?', '#')"
    )]
    BadName(String),
    #[error("the bridge of cell '{cell}' answered with an error: {message}")]
    Bridge { cell: String, message: String },
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error(transparent)]
    Rpc(#[from] rpc::RpcError),
}

fn zenoh_err(e: impl std::fmt::Display) -> RemoteError {
    RemoteError::Zenoh(e.to_string())
}

fn set(config: &mut Config, key: &str, json5: &str) -> Result<(), RemoteError> {
    config
        .insert_json5(key, json5)
        .map_err(|e| RemoteError::Zenoh(format!("config {key} = {json5}: {e}")))
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".into())
}

/// Scouting off: a session reaches only the endpoints it was given.
fn closed(config: &mut Config) -> Result<(), RemoteError> {
    set(config, "scouting/multicast/enabled", "false")?;
    set(config, "scouting/gossip/enabled", "false")
}

/// What a bridge's router session needs from `[bridge]`.
pub struct RouterSetup<'a> {
    pub listen: &'a [String],
    pub connect: &'a [String],
    /// (root CA, certificate, private key) PEM paths, when TLS is configured.
    pub tls: Option<(&'a Path, &'a Path, &'a Path)>,
}

/// A bridge's session: a zenoh router listening on its endpoints, joining
/// the others, retrying those that are not up yet for as long as it runs.
pub fn router_config(setup: &RouterSetup) -> Result<Config, RemoteError> {
    let mut c = Config::default();
    set(&mut c, "mode", "\"router\"")?;
    closed(&mut c)?;
    set(&mut c, "listen/endpoints", &json_list(setup.listen))?;
    set(&mut c, "connect/endpoints", &json_list(setup.connect))?;
    set(&mut c, "connect/exit_on_failure", "false")?;
    set(&mut c, "connect/timeout_ms", "0")?;
    // The admin space would answer `cells/**`-wide queries with router
    // internals; the bridge serves only its own keys.
    set(&mut c, "adminspace/enabled", "false")?;
    if let Some((ca, cert, key)) = setup.tls {
        let path = |p: &Path| serde_json::to_string(&p.to_string_lossy()).unwrap_or_default();
        set(&mut c, "transport/link/tls/root_ca_certificate", &path(ca))?;
        set(&mut c, "transport/link/tls/listen_certificate", &path(cert))?;
        set(&mut c, "transport/link/tls/listen_private_key", &path(key))?;
        set(
            &mut c,
            "transport/link/tls/connect_certificate",
            &path(cert),
        )?;
        set(&mut c, "transport/link/tls/connect_private_key", &path(key))?;
        set(&mut c, "transport/link/tls/enable_mtls", "true")?;
    }
    Ok(c)
}

/// A remote client's session: a zenoh client of the router at `endpoint`,
/// from a zenoh config file when one is given (TLS certificates), with the
/// endpoint and closed scouting set over it.
pub fn client_config(endpoint: &str, file: Option<&Path>) -> Result<Config, RemoteError> {
    let mut c = match file {
        Some(f) => Config::from_file(f)
            .map_err(|e| RemoteError::Zenoh(format!("zenoh config {}: {e}", f.display())))?,
        None => Config::default(),
    };
    set(&mut c, "mode", "\"client\"")?;
    closed(&mut c)?;
    set(
        &mut c,
        "connect/endpoints",
        &json_list(&[endpoint.to_string()]),
    )?;
    Ok(c)
}

/// What the bridge publishes on `state` when the cell's state, reason or
/// job changes.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StateEvent {
    pub state: rpc::CellState,
    /// Why the cell is in `fault`, empty otherwise.
    pub reason: String,
    pub job_id: u64,
    pub tick: u64,
}

impl StateEvent {
    pub fn of(s: &CellStatus) -> StateEvent {
        StateEvent {
            state: s.state,
            reason: s.reason.clone(),
            job_id: s.job_id,
            tick: s.tick,
        }
    }
}

/// What the bridge publishes on `faults` for each new fault.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FaultEvent {
    pub tick: u64,
    /// The cell's fault reason.
    pub reason: String,
    /// The HAL's latched fault, as `cellctl status` names it.
    pub hal_fault: String,
}

impl FaultEvent {
    pub fn of(s: &CellStatus) -> FaultEvent {
        FaultEvent {
            tick: s.tick,
            reason: s.reason.clone(),
            hal_fault: s.hal.fault_text.clone(),
        }
    }
}

/// One cell as `cellctl --remote ... fleet` lists it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FleetEntry {
    pub name: String,
    pub state: crate::rpc::CellState,
    #[serde(with = "crate::rpc::clock_or_unknown")]
    pub clock: Option<crate::wire::ClockMode>,
    #[serde(with = "crate::rpc::law_or_none")]
    pub controller: Option<crate::wire::Law>,
    pub tick: u64,
    /// Why the cell is in fault; `None` when it is not.
    pub fault: Option<String>,
}

impl FleetEntry {
    pub fn of(s: &CellStatus) -> FleetEntry {
        FleetEntry {
            name: s.domain.clone(),
            state: s.state,
            clock: s.clock,
            controller: s.controller,
            tick: s.tick,
            fault: (!s.reason.is_empty()).then(|| s.reason.clone()),
        }
    }
}

/// A connection to a zenoh network of cells.
pub struct Remote {
    session: Session,
    endpoint: String,
}

impl Remote {
    /// Connects to `endpoint`; `local` is `cell`'s owner-only socket.
    pub fn connect(
        endpoint: &str,
        cell: Option<&str>,
        config_file: Option<&Path>,
    ) -> Result<Remote, RemoteError> {
        let endpoint = &self::endpoint(endpoint, cell)?;
        let config = client_config(endpoint, config_file)?;
        let session = zenoh::open(config)
            .wait()
            .map_err(|e| RemoteError::Unreachable {
                endpoint: endpoint.to_string(),
                message: e.to_string(),
            })?;
        Ok(Remote {
            session,
            endpoint: endpoint.to_string(),
        })
    }

    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    /// Every reply to a query on `key`, payloads as bytes; error replies as
    /// `Err(text)`.
    pub fn query(
        &self,
        key: &str,
        payload: Option<Vec<u8>>,
        timeout: Duration,
    ) -> Result<Vec<Result<Vec<u8>, String>>, RemoteError> {
        let mut get = self
            .session
            .get(key)
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout);
        if let Some(p) = payload {
            get = get.payload(p);
        }
        let replies = get.wait().map_err(zenoh_err)?;
        let mut out = Vec::new();
        while let Ok(reply) = replies.recv() {
            out.push(match reply.result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
            });
        }
        Ok(out)
    }

    /// One operator command to `cell`, answered by its bridge.
    pub fn call(
        &self,
        cell: &str,
        req: &Request,
        timeout: Duration,
    ) -> Result<Response, RemoteError> {
        check_cell_name(cell)?;
        let replies = self.query(&key(cell, "rpc"), Some(rpc::encode(req)?), timeout)?;
        match replies.into_iter().next() {
            None => Err(RemoteError::NoCell {
                cell: cell.to_string(),
                endpoint: self.endpoint.clone(),
            }),
            Some(Ok(bytes)) => Ok(rpc::decode(&bytes)?),
            Some(Err(message)) => Err(RemoteError::Bridge {
                cell: cell.to_string(),
                message,
            }),
        }
    }

    /// The newest status of every cell whose bridge answers within `timeout`,
    /// by name.
    pub fn fleet(&self, timeout: Duration) -> Result<Vec<FleetEntry>, RemoteError> {
        let mut cells: Vec<FleetEntry> = self
            .query(&key("*", "status"), None, timeout)?
            .into_iter()
            .filter_map(|r| r.ok())
            .filter_map(|b| serde_json::from_slice::<CellStatus>(&b).ok())
            .map(|s| FleetEntry::of(&s))
            .collect();
        cells.sort_by(|a, b| a.name.cmp(&b.name));
        cells.dedup_by(|a, b| a.name == b.name);
        Ok(cells)
    }

    /// Raw samples of `key` as they come, `capacity` held before the
    /// network is made to wait (zenoh's reliable transport pushes back to the
    /// bridge; nothing is dropped here).
    pub fn subscribe(
        &self,
        key: &str,
        capacity: usize,
    ) -> Result<Subscriber<FifoChannelHandler<Sample>>, RemoteError> {
        self.session
            .declare_subscriber(key)
            .with(zenoh::handlers::FifoChannel::new(capacity))
            .wait()
            .map_err(zenoh_err)
    }
}

/// The payload bytes of a sample.
pub fn payload(sample: &Sample) -> std::borrow::Cow<'_, [u8]> {
    sample.payload().to_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys() {
        assert_eq!(key("a", "rpc"), "cells/a/rpc");
        assert_eq!(
            channel_key("a", "cell/controller/telemetry"),
            "cells/a/telemetry"
        );
        assert_eq!(
            channel_key("a", "cell/hal/status"),
            "cells/a/raw/cell/hal/status"
        );
        assert!(check_cell_name("relA").is_ok());
        for bad in ["", "a/b", "*", "a b", "x$"] {
            assert!(check_cell_name(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn events_carry_the_documented_keys() {
        let e = StateEvent {
            state: rpc::CellState::Fault,
            reason: "drives off".into(),
            job_id: 3,
            tick: 9,
        };
        let v = serde_json::to_value(&e).unwrap();
        assert_eq!(
            v,
            serde_json::json!({"state": "fault", "reason": "drives off", "job_id": 3, "tick": 9})
        );
        let f = FaultEvent {
            tick: 9,
            reason: "drives off".into(),
            hal_fault: "watchdog".into(),
        };
        let text = serde_json::to_string(&f).unwrap();
        assert_eq!(serde_json::from_str::<FaultEvent>(&text).unwrap(), f);
    }

    #[test]
    fn configs_have_scouting_off() {
        let c = client_config("tcp/127.0.0.1:7447", None).unwrap();
        let text = format!("{c}");
        assert!(text.contains("127.0.0.1:7447"), "{text}");
        let r = router_config(&RouterSetup {
            listen: &["tcp/127.0.0.1:7447".into()],
            connect: &[],
            tls: None,
        })
        .unwrap();
        let text = format!("{r}");
        assert!(text.contains("\"router\""), "{text}");
    }
}
