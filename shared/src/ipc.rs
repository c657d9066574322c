//! Opening the cell's iceoryx2 services, one domain per cell.
//!
//! A domain is the iceoryx2 `global.prefix` (`<domain>_<uid>_`): two cells (or a
//! test and a running cell) with different `CELL_DOMAIN` share no shared-memory
//! resource and cannot see each other's services, and neither can two users'
//! cells of the same name. Each user has an iceoryx2 root directory of their
//! own (`root_dir`, owner-only), so another user's directory never stands in
//! the way. The config is built in code, so no process depends on an
//! `iceoryx2.toml` in its working directory.
//!
//! Threat model: other users are not trusted. Every file of a domain is
//! owner-only: iceoryx2 makes its shared memory 0600, except the node-id
//! management file (`*.global_mgmt`, 0666 by design in 0.10), which `node`
//! closes to 0600 as soon as it exists. A domain with a file of another user,
//! or a management file that is not the size iceoryx2 writes, is refused with
//! the file's name; it is never joined.

use crate::channels::Spec;
use crate::schema::Payload;
use iceoryx2::config::Config;
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::server::ServerCreateError;
use std::fmt::Debug;

pub type Pub<T> = Publisher<ipc::Service, T, ()>;
pub type Sub<T> = Subscriber<ipc::Service, T, ()>;
pub type CellNode = Node<ipc::Service>;

#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("CELL_DOMAIN '{0}' is not valid: use 1 to 32 letters, digits, '-' or '_'")]
    Domain(String),
    #[error("cannot create iceoryx2 node '{name}' in domain '{domain}': {detail}")]
    Node {
        name: String,
        domain: String,
        detail: String,
    },
    #[error("domain '{domain}' belongs to another user (uid {owner}, found {path}); a cell only trusts processes of its own user: pick another CELL_DOMAIN")]
    ForeignDomain {
        domain: String,
        owner: u32,
        path: String,
    },
    #[error("the iceoryx2 root directory {path} cannot be trusted: {why}; remove it or set CELL_IPC_ROOT to a directory of your own")]
    UnsafeRoot { path: String, why: String },
    #[error("the iceoryx2 management file {path} of domain '{domain}' was tampered with ({why}); with no cell of yours running in the domain, scripts/down.sh removes it")]
    Tampered {
        domain: String,
        path: String,
        why: String,
    },
    #[error("cannot open channel {channel}: {detail}")]
    Service { channel: String, detail: String },
    #[error("{channel} admits {max} {port}{plural} and {holders} already holds it in domain '{domain}': stop it first (scripts/down.sh stops the cell) or use another CELL_DOMAIN", plural = if *max == 1 { "" } else { "s" })]
    Taken {
        port: &'static str,
        channel: String,
        max: usize,
        holders: String,
        domain: String,
    },
    #[error("{channel} was created by another program with room for {found} publishers, where the channel table admits {contract}; with no cell running in domain '{domain}', scripts/down.sh clears it")]
    Forged {
        channel: String,
        found: usize,
        contract: usize,
        domain: String,
    },
    #[error("cannot create a {port} port on {channel}: {detail}")]
    Port {
        port: &'static str,
        channel: String,
        detail: String,
    },
}

/// The cell's domain: `$CELL_DOMAIN`, default `cell`.
pub fn domain() -> Result<String, IpcError> {
    let d = std::env::var("CELL_DOMAIN").unwrap_or_else(|_| "cell".to_string());
    let ok = !d.is_empty()
        && d.len() <= 32
        && d.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if ok {
        Ok(d)
    } else {
        Err(IpcError::Domain(d))
    }
}

fn uid() -> u32 {
    // SAFETY: getuid has no preconditions.
    unsafe { libc::getuid() }
}

/// This user's iceoryx2 root directory: `$CELL_IPC_ROOT`, or
/// `/tmp/iceoryx2-<uid>`. Every process of a cell must use the same one.
pub fn root_dir() -> std::path::PathBuf {
    match std::env::var_os("CELL_IPC_ROOT") {
        Some(p) if !p.is_empty() => std::path::PathBuf::from(p),
        _ => std::path::PathBuf::from(format!("/tmp/iceoryx2-{}", uid())),
    }
}

/// The name prefix of every iceoryx2 resource of `domain`.
pub fn prefix(domain: &str) -> String {
    format!("{domain}_{}_", uid())
}

/// Creates `dir` owner-only if it is missing, and refuses one that is a
/// symlink, another user's, or open to others; `Err` says why. The iceoryx2
/// root and the bridge's socket directory are both such directories.
pub fn ensure_private_dir(dir: &std::path::Path) -> Result<(), String> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
    if let Err(e) = std::fs::DirBuilder::new().mode(0o700).create(dir) {
        if e.kind() != std::io::ErrorKind::AlreadyExists {
            return Err(format!("cannot create it: {e}"));
        }
    }
    let m = std::fs::symlink_metadata(dir).map_err(|e| e.to_string())?;
    if m.file_type().is_symlink() || !m.is_dir() {
        return Err("it is not a directory".into());
    }
    if m.uid() != uid() {
        return Err(format!("it belongs to uid {}", m.uid()));
    }
    if m.permissions().mode() & 0o077 != 0 {
        return Err(format!(
            "its mode is {:o}, open to other users",
            m.permissions().mode() & 0o777
        ));
    }
    Ok(())
}

/// iceoryx2 config of a domain.
pub fn config(domain: &str) -> Result<Config, IpcError> {
    let root = root_dir();
    ensure_private_dir(&root).map_err(|why| IpcError::UnsafeRoot {
        path: root.display().to_string(),
        why,
    })?;
    let mut cfg = Config::default();
    cfg.global.prefix = FileName::new(prefix(domain).as_bytes())
        .map_err(|_| IpcError::Domain(domain.to_string()))?;
    let mut dir = root.display().to_string();
    if !dir.ends_with('/') {
        dir.push('/');
    }
    cfg.global.set_root_path(
        &Path::new(dir.as_bytes()).map_err(|_| IpcError::UnsafeRoot {
            path: dir.clone(),
            why: "not a usable path".into(),
        })?,
    );
    Ok(cfg)
}

/// The names of the live nodes of `domain` (cell-hal, cell-controller, ...),
/// without creating a node or any other resource.
pub fn live_nodes(domain: &str) -> Result<Vec<String>, IpcError> {
    use iceoryx2::node::NodeView;
    let cfg = config(domain)?;
    let mut names = Vec::new();
    Node::<ipc::Service>::list(&cfg, |state| {
        if let NodeState::Alive(view) = state {
            if let Some(d) = view.details() {
                names.push(d.name().to_string());
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Node {
        name: "*".into(),
        domain: domain.into(),
        detail: format!("listing nodes: {e:?}"),
    })?;
    names.sort();
    Ok(names)
}

/// A node of the current domain. Real-time processes pass `handle_signals = false`
/// and install their own SIGINT/SIGTERM handling (see `rt::Shutdown`).
pub fn node(name: &str, handle_signals: bool) -> Result<CellNode, IpcError> {
    node_in(&domain()?, name, handle_signals)
}

/// A node of `domain` (see `node`).
pub fn node_in(domain: &str, name: &str, handle_signals: bool) -> Result<CellNode, IpcError> {
    let domain = domain.to_string();
    check_owner(&domain)?;
    let cfg = config(&domain)?;
    let err = |detail: String| IpcError::Node {
        name: name.into(),
        domain: domain.clone(),
        detail,
    };
    let node_name = NodeName::new(name).map_err(|e| err(format!("{e:?}")))?;
    let mode = if handle_signals {
        SignalHandlingMode::HandleTerminationRequests
    } else {
        SignalHandlingMode::Disabled
    };
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&cfg)
        .signal_handling_mode(mode)
        .create::<ipc::Service>()
        .map_err(|e| match e {
            iceoryx2::node::NodeCreationFailure::UnableToGenerateUniqueNodeId => {
                IpcError::Tampered {
                    domain: domain.clone(),
                    path: mgmt_files(&domain)
                        .first()
                        .map_or("/dev/shm/*global_mgmt".into(), |p| p.display().to_string()),
                    why: "iceoryx2 cannot read a node id from it".into(),
                }
            }
            e => err(format!("{e:?}")),
        })?;
    close_mgmt_files(&domain);
    Ok(node)
}

/// The domain's node-id management files in /dev/shm (one per iceoryx2 version).
fn mgmt_files(domain: &str) -> Vec<std::path::PathBuf> {
    let prefix = prefix(domain);
    let Ok(rd) = std::fs::read_dir("/dev/shm") else {
        return Vec::new();
    };
    rd.flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(&prefix) && n.ends_with(".global_mgmt"))
        })
        .collect()
}

/// Makes the domain's management files owner-only: iceoryx2 0.10 creates
/// them 0666 so that any user could join a domain, which this cell does not
/// want. Another user cannot change the mode of a file of ours.
fn close_mgmt_files(domain: &str) {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    for p in mgmt_files(domain) {
        if let Ok(m) = std::fs::symlink_metadata(&p) {
            if m.uid() == uid() && m.permissions().mode() & 0o077 != 0 {
                let _ = std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600));
            }
        }
    }
}

/// Removes every iceoryx2 resource of a domain: its shared memory and the
/// files under iceoryx2's root (what `scripts/down.sh` does). For domains no
/// process uses any more: a test's, a bench's, a stopped cell's.
pub fn remove_domain(domain: &str) {
    let prefix = prefix(domain);
    fn walk(dir: &std::path::Path, prefix: &str) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let p = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(prefix) {
                let _ = if p.is_dir() {
                    std::fs::remove_dir_all(&p)
                } else {
                    std::fs::remove_file(&p)
                };
            } else if p.is_dir() {
                walk(&p, prefix);
            }
        }
    }
    walk(std::path::Path::new("/dev/shm"), &prefix);
    walk(&root_dir(), &prefix);
}

/// Whether a file of a domain is one a process of the cell may open by its
/// name: the node-id management file, a service's static config, and a
/// service's dynamic config, whose names follow from the service's name.
/// The other files of a domain (data segments, connections) are named by
/// port ids drawn at random when a port is made, so a file another user
/// placed there is never one the cell opens.
fn opened_by_name(name: &str) -> bool {
    name.ends_with(".global_mgmt") || name.ends_with(".service") || name.ends_with(".dynamic")
}

/// Refuses to join a domain with a file another user made where the cell
/// would open one of its own, or whose management file is not the 16 bytes
/// iceoryx2 writes (someone overwrote it while it was open to others).
/// Another user's file of any other name is no threat and locks no one out.
fn check_owner(domain: &str) -> Result<(), IpcError> {
    use std::os::unix::fs::MetadataExt;
    let me = uid();
    let prefix = prefix(domain);
    let root = root_dir();
    let mut dirs = vec![std::path::PathBuf::from("/dev/shm")];
    for sub in ["nodes", "services"] {
        dirs.push(root.join(sub));
    }
    for dir in dirs {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if !name.starts_with(&prefix) {
                continue;
            }
            let Ok(m) = std::fs::symlink_metadata(e.path()) else {
                continue;
            };
            let path = e.path().display().to_string();
            if m.uid() != me && opened_by_name(&name) {
                return Err(IpcError::ForeignDomain {
                    domain: domain.into(),
                    owner: m.uid(),
                    path,
                });
            }
            if name.ends_with(".global_mgmt") {
                let len = settled_len(&e.path(), m.len());
                if len != MGMT_FILE_BYTES {
                    return Err(IpcError::Tampered {
                        domain: domain.into(),
                        path,
                        why: format!("{len} bytes, not {MGMT_FILE_BYTES}"),
                    });
                }
            }
        }
    }
    Ok(())
}

/// The management file's size once a peer that is creating it has written
/// it: iceoryx2 creates the file empty and writes its 16 bytes after, so a
/// process of the cell starting at the same moment can see it short. Only a
/// size that stays wrong for `MGMT_SETTLE` counts.
fn settled_len(path: &std::path::Path, mut len: u64) -> u64 {
    let t0 = std::time::Instant::now();
    while len != MGMT_FILE_BYTES && t0.elapsed() < MGMT_SETTLE {
        std::thread::sleep(std::time::Duration::from_millis(10));
        match std::fs::symlink_metadata(path) {
            Ok(m) => len = m.len(),
            // Removed meanwhile (its creator gave up): nothing to judge.
            Err(_) => return MGMT_FILE_BYTES,
        }
    }
    len
}

/// How long a management file may take to reach its size.
const MGMT_SETTLE: std::time::Duration = std::time::Duration::from_millis(500);

/// Size of iceoryx2 0.10's node-id management file.
const MGMT_FILE_BYTES: u64 = 16;

fn service<T: Payload + Debug + ZeroCopySend>(
    node: &CellNode,
    spec: &Spec<T>,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
    IpcError,
> {
    let name = ServiceName::new(spec.name).map_err(|e| IpcError::Service {
        channel: spec.name.into(),
        detail: format!("{e:?}"),
    })?;
    let q = spec.qos;
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .subscriber_max_buffer_size(q.buffer)
        .history_size(q.history)
        .enable_safe_overflow(q.safe_overflow)
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .max_nodes(q.max_publishers + q.max_subscribers + 4)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            channel: spec.name.into(),
            detail: format!(
                "{e:?} (a cell of another build or user may hold it; scripts/down.sh clears the domain)"
            ),
        })
        .and_then(|f| {
            // Opening takes an existing service's limits as they are: one
            // made with more publisher slots than the table admits would let
            // a second publisher in beside the cell's own.
            let found = f.static_config().max_publishers();
            if found > q.max_publishers {
                return Err(IpcError::Forged {
                    channel: spec.name.into(),
                    found,
                    contract: q.max_publishers,
                    domain: domain().unwrap_or_default(),
                });
            }
            Ok(f)
        })
}

/// The processes that hold ports of a service: each node's name and pid,
/// from its node id.
fn holders(
    domain: &str,
    ids: &[iceoryx2::identifiers::UniqueNodeId],
) -> Vec<(String, Option<u32>)> {
    use iceoryx2::node::NodeView;
    let mut names = Vec::new();
    if let Ok(cfg) = config(domain) {
        let _ = Node::<ipc::Service>::list(&cfg, |state| {
            if let NodeState::Alive(view) = state {
                if let Some(d) = view.details() {
                    names.push((*view.id(), d.name().to_string()));
                }
            }
            CallbackProgression::Continue
        });
    }
    ids.iter()
        .map(|id| {
            let name = names
                .iter()
                .find(|(n, _)| n == id)
                .map_or_else(|| "?".to_string(), |(_, s)| s.clone());
            let pid = id.pid::<ipc::Service>().ok().map(|p| p.value() as u32);
            (name, pid)
        })
        .collect()
}

/// The named holders of a full channel, for `IpcError::Taken`.
fn taken(
    port: &'static str,
    channel: &str,
    max: usize,
    ids: &[iceoryx2::identifiers::UniqueNodeId],
) -> IpcError {
    let domain = domain().unwrap_or_default();
    let holders: Vec<String> = holders(&domain, ids)
        .into_iter()
        .map(|(name, pid)| match pid {
            Some(pid) => format!("{name} (pid {pid})"),
            None => name,
        })
        .collect();
    IpcError::Taken {
        port,
        channel: channel.into(),
        max,
        holders: if holders.is_empty() {
            "another process".into()
        } else {
            holders.join(" and ")
        },
        domain,
    }
}

pub fn publisher<T: Payload + Debug + ZeroCopySend>(
    node: &CellNode,
    spec: &Spec<T>,
) -> Result<Pub<T>, IpcError> {
    let f = service(node, spec)?;
    f.publisher_builder()
        .max_loaned_samples(2)
        .create()
        .map_err(|e| match e {
            PublisherCreateError::ExceedsMaxSupportedPublishers => {
                let mut ids = Vec::new();
                f.dynamic_config().list_publishers(|p| {
                    ids.push(p.node_id);
                    CallbackProgression::Continue
                });
                taken("publisher", spec.name, spec.qos.max_publishers, &ids)
            }
            e => IpcError::Port {
                port: "publisher",
                channel: spec.name.into(),
                detail: format!("{e:?}"),
            },
        })
}

/// Sends `v` on a loop channel: loan, write, send. A failed loan (every
/// sample out) drops `v`; the loops count what the peer never answered.
#[inline]
pub fn send<T: Debug + ZeroCopySend + Copy>(p: &Pub<T>, v: T) {
    if let Ok(s) = p.loan_uninit() {
        let _ = s.write_payload(v).send();
    }
}

/// Loans a block payload holding `parts` (in order, at most the block's
/// capacity) as its first samples, every other byte zero: what `loan()` and a
/// copy of each sample give, without the default block `loan()` builds on
/// the stack and copies in first, two more passes over about 10 KB a block.
/// The caller sets the header.
pub fn loan_block<B: crate::channels::Block + Debug + ZeroCopySend>(
    p: &Pub<B>,
    parts: [&[B::Sample]; 2],
) -> Result<iceoryx2::sample_mut::SampleMut<ipc::Service, B, ()>, iceoryx2::port::LoanError> {
    let mut s = p.loan_uninit()?;
    let base = s.payload_mut().as_mut_ptr() as *mut u8;
    let width = std::mem::size_of::<B::Sample>();
    let end = B::SAMPLES_AT + B::CAPACITY * width;
    // SAFETY: `Block`'s contract puts `CAPACITY` samples at `SAMPLES_AT`
    // inside `B` (so `end <= size_of::<B>()`) and makes any bytes of the
    // header a value; each byte of the payload is written once below, so it
    // is initialised when `assume_init` runs. The parts are other memory.
    unsafe {
        std::ptr::write_bytes(base, 0, B::SAMPLES_AT);
        let first = base.add(B::SAMPLES_AT) as *mut B::Sample;
        let mut at = 0;
        for part in parts {
            let k = part.len().min(B::CAPACITY - at);
            std::ptr::copy_nonoverlapping(part.as_ptr(), first.add(at), k);
            at += k;
        }
        std::ptr::write_bytes(first.add(at), 0, B::CAPACITY - at);
        std::ptr::write_bytes(base.add(end), 0, std::mem::size_of::<B>() - end);
        Ok(s.assume_init())
    }
}

/// A subscriber; `buffer` below the channel's maximum makes a lighter port.
pub fn subscriber<T: Payload + Debug + ZeroCopySend>(
    node: &CellNode,
    spec: &Spec<T>,
    buffer: Option<usize>,
) -> Result<Sub<T>, IpcError> {
    let f = service(node, spec)?;
    let b = f.subscriber_builder();
    let b = match buffer {
        Some(n) => b.buffer_size(n.min(spec.qos.buffer)),
        None => b,
    };
    b.create().map_err(|e| IpcError::Port {
        port: "subscriber",
        channel: spec.name.into(),
        detail: format!("{e:?}"),
    })
}

/// A live service of the domain, as discovery sees it.
#[derive(Debug, Clone)]
pub struct LiveService {
    pub name: String,
    pub pattern: &'static str,
    pub type_name: String,
    /// Nodes attached to the service.
    pub nodes: usize,
}

/// Every service currently in the domain.
pub fn list_services(domain: &str) -> Result<Vec<LiveService>, IpcError> {
    let cfg = config(domain)?;
    let mut out = Vec::new();
    ipc::Service::list(&cfg, |s| {
        let sc = &s.static_details;
        use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as P;
        let (pattern, type_name) = match sc.messaging_pattern() {
            P::PublishSubscribe(p) => (
                "publish_subscribe",
                p.message_type_details().payload.type_name().to_string(),
            ),
            P::RequestResponse(_) => ("request_response", "[u8] (bincode rpc)".to_string()),
            P::Event(_) => ("event", String::new()),
            _ => ("other", String::new()),
        };
        let nodes = s.dynamic_details.as_ref().map_or(0, |d| d.nodes.len());
        out.push(LiveService {
            name: sc.name().to_string(),
            pattern,
            type_name,
            nodes,
        });
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Service {
        channel: "*".into(),
        detail: format!("{e:?}"),
    })?;
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Live publisher and subscriber counts of a contract channel, `None` when the
/// service does not exist. Opening a service creates no port, so this never
/// touches a publisher's send path.
pub fn port_counts<T: Payload + Debug + ZeroCopySend>(
    node: &CellNode,
    spec: &Spec<T>,
) -> Option<(usize, usize)> {
    let name = ServiceName::new(spec.name).ok()?;
    let f = node
        .service_builder(&name)
        .publish_subscribe::<T>()
        .open()
        .ok()?;
    let d = f.dynamic_config();
    Some((d.number_of_publishers(), d.number_of_subscribers()))
}

/// The names of the nodes that hold the publishers and the subscribers of a
/// contract channel (`None` when the service does not exist); opening the
/// service creates no port.
pub fn port_owners<T: Payload + Debug + ZeroCopySend>(
    node: &CellNode,
    domain: &str,
    spec: &Spec<T>,
) -> Option<(Vec<String>, Vec<String>)> {
    let name = ServiceName::new(spec.name).ok()?;
    let f = node
        .service_builder(&name)
        .publish_subscribe::<T>()
        .open()
        .ok()?;
    let d = f.dynamic_config();
    let (mut pubs, mut subs) = (Vec::new(), Vec::new());
    d.list_publishers(|p| {
        pubs.push(p.node_id);
        CallbackProgression::Continue
    });
    d.list_subscribers(|s| {
        subs.push(s.node_id);
        CallbackProgression::Continue
    });
    let name_only = |ids: &[_]| holders(domain, ids).into_iter().map(|(n, _)| n).collect();
    Some((name_only(&pubs), name_only(&subs)))
}

pub type RpcServer = iceoryx2::port::server::Server<ipc::Service, [u8], (), [u8], ()>;
pub type RpcActive = iceoryx2::active_request::ActiveRequest<ipc::Service, [u8], (), [u8], ()>;

type RpcFactory = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    [u8],
    (),
    [u8],
    (),
>;

fn rpc_factory(node: &CellNode, create: bool) -> Result<RpcFactory, IpcError> {
    let rpc = &crate::channels::RPC;
    let name = ServiceName::new(rpc.name).map_err(|e| IpcError::Service {
        channel: rpc.name.into(),
        detail: format!("{e:?}"),
    })?;
    let b = node
        .service_builder(&name)
        .request_response::<[u8], [u8]>()
        .max_clients(rpc.max_clients)
        .max_servers(1)
        .max_active_requests_per_client(rpc.max_active_requests_per_client)
        .max_response_buffer_size(rpc.max_response_buffer)
        .max_nodes(rpc.max_clients + 8);
    let fail = |d: String| IpcError::Service {
        channel: rpc.name.into(),
        detail: d,
    };
    if create {
        b.open_or_create().map_err(|e| fail(format!("{e:?}")))
    } else {
        b.open().map_err(|e| fail(format!("{e:?}")))
    }
}

/// The largest encoded RPC answer [bytes] (`channels::RPC`).
pub const RPC_MAX_RESPONSE: usize = crate::channels::RPC.max_response_bytes;
/// The largest encoded RPC request [bytes] (`channels::RPC`).
pub const RPC_MAX_REQUEST: usize = crate::channels::RPC.max_request_bytes;
/// Operator clients served at once (`channels::RPC`).
pub const RPC_MAX_CLIENTS: usize = crate::channels::RPC.max_clients;

/// The supervisor's end of the operator RPC.
pub fn rpc_server(node: &CellNode) -> Result<RpcServer, IpcError> {
    let f = rpc_factory(node, true)?;
    f.server_builder()
        .initial_max_slice_len(RPC_MAX_RESPONSE)
        .allocation_strategy(AllocationStrategy::Static)
        .create()
        .map_err(|e| match e {
            ServerCreateError::ExceedsMaxSupportedServers => {
                let mut ids = Vec::new();
                f.dynamic_config().list_servers(|p| {
                    ids.push(p.node_id);
                    CallbackProgression::Continue
                });
                taken("server", crate::channels::RPC.name, 1, &ids)
            }
            e => IpcError::Port {
                port: "server",
                channel: crate::channels::RPC.name.into(),
                detail: format!("{e:?}"),
            },
        })
}

/// Answers one request with encoded bytes.
pub fn respond(req: &RpcActive, bytes: &[u8]) -> Result<(), IpcError> {
    let err = |d: String| IpcError::Port {
        port: "server",
        channel: crate::channels::RPC.name.into(),
        detail: d,
    };
    if bytes.len() > RPC_MAX_RESPONSE {
        return Err(err(format!(
            "the answer has {} bytes, more than the RPC limit of {RPC_MAX_RESPONSE}",
            bytes.len()
        )));
    }
    let r = req
        .loan_slice_uninit(bytes.len())
        .map_err(|e| err(format!("{e:?}")))?;
    r.write_from_slice(bytes)
        .send()
        .map_err(|e| err(format!("{e:?}")))
}

#[derive(Debug, thiserror::Error)]
pub enum CallError {
    #[error("no cell is running in domain '{0}' (start one with scripts/up.sh)")]
    NoCell(String),
    #[error("the supervisor of domain '{domain}' is not running ({up} up); scripts/up.sh starts what is missing")]
    NoSupervisor { domain: String, up: String },
    #[error("the operator service of domain '{0}' has all {RPC_MAX_CLIENTS} client slots taken (idle clients, e.g. open Python sessions, hold them); close some and retry. `cellctl abort` and `cellctl disable` work regardless")]
    Busy(String),
    #[error("the supervisor of domain '{0}' did not answer within {1:?}")]
    Timeout(String, std::time::Duration),
    #[error(transparent)]
    Ipc(#[from] IpcError),
}

/// The client type of the operator RPC.
pub type RpcClientPort = iceoryx2::port::client::Client<ipc::Service, [u8], (), [u8], ()>;

/// A connection to the supervisor's RPC, kept for many calls: each new client
/// costs a connection set-up and tear-down on both sides.
pub struct RpcClient {
    factory: RpcFactory,
    client: RpcClientPort,
    domain: String,
}

impl RpcClient {
    pub fn connect(node: &CellNode) -> Result<RpcClient, CallError> {
        let domain = domain()?;
        let factory = rpc_factory(node, false).map_err(|_| CallError::NoCell(domain.clone()))?;
        let client = factory
            .client_builder()
            .initial_max_slice_len(RPC_MAX_REQUEST)
            .create()
            .map_err(|e| match e {
                iceoryx2::service::port_factory::client::ClientCreateError::ExceedsMaxSupportedClients => {
                    CallError::Busy(domain.clone())
                }
                e => client_error(format!("{e:?}")).into(),
            })?;
        Ok(RpcClient {
            factory,
            client,
            domain,
        })
    }

    /// Sends one request to the supervisor and waits for its answer.
    pub fn call(&self, bytes: &[u8], timeout: std::time::Duration) -> Result<Vec<u8>, CallError> {
        if self.factory.dynamic_config().number_of_servers() == 0 {
            return Err(CallError::NoCell(self.domain.clone()));
        }
        if bytes.len() > RPC_MAX_REQUEST {
            return Err(client_error(format!(
                "the request has {} bytes, more than the RPC limit of {RPC_MAX_REQUEST}",
                bytes.len()
            ))
            .into());
        }
        let err = |e: &dyn Debug| client_error(format!("{e:?}"));
        let req = self
            .client
            .loan_slice_uninit(bytes.len())
            .map_err(|e| err(&e))?;
        let pending = req.write_from_slice(bytes).send().map_err(|e| err(&e))?;
        // A resting supervisor looks again at once, not at its next cycle.
        crate::doorbell::ring_once(&self.domain, crate::doorbell::Side::Operator);
        let t0 = std::time::Instant::now();
        loop {
            if let Some(r) = pending.receive().map_err(|e| err(&e))? {
                return Ok(r.payload().to_vec());
            }
            if t0.elapsed() > timeout {
                return Err(CallError::Timeout(self.domain.clone(), timeout));
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }
}

fn client_error(detail: String) -> IpcError {
    IpcError::Port {
        port: "client",
        channel: crate::channels::RPC.name.into(),
        detail,
    }
}

/// One request on a new connection (see `RpcClient` for many).
pub fn call(
    node: &CellNode,
    bytes: &[u8],
    timeout: std::time::Duration,
) -> Result<Vec<u8>, CallError> {
    RpcClient::connect(node)?.call(bytes, timeout)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::channels::{self, TelemetryBlock, TelemetrySample, TELEMETRY_BLOCK};

    fn sample(tick: u64) -> TelemetrySample {
        TelemetrySample {
            tick,
            q_rad: [tick as f64, -1.5, 2.5],
            contour_error_m: 1e-6 * tick as f64,
            ..Default::default()
        }
    }

    /// A block from two parts arrives as the parts in order and every other
    /// byte zero; a full one as it was.
    #[test]
    fn a_loaned_block_holds_its_parts_and_zeros_elsewhere() {
        let domain = format!("blk{}", std::process::id());
        let node = node_in(&domain, "block-test", false).unwrap();
        let publisher = publisher(&node, &channels::TELEMETRY).unwrap();
        let sub = subscriber(&node, &channels::TELEMETRY, None).unwrap();
        let full: Vec<TelemetrySample> = (100..100 + TELEMETRY_BLOCK as u64).map(sample).collect();
        let (a, b) = ([sample(1), sample(2)], [sample(3)]);
        for parts in [[&full[..], &[][..]], [&a[..], &b[..]]] {
            let mut s = loan_block(&publisher, parts).unwrap();
            s.payload_mut().count = (parts[0].len() + parts[1].len()) as u32;
            s.send().unwrap();
        }
        let first = *sub.receive().unwrap().unwrap();
        assert_eq!(first.samples.to_vec(), full);
        let got: TelemetryBlock = *sub.receive().unwrap().unwrap();
        let expected = TelemetryBlock {
            count: 3,
            samples: std::array::from_fn(|i| match i {
                0..=2 => sample(i as u64 + 1),
                _ => TelemetrySample::default(),
            }),
            ..Default::default()
        };
        assert_eq!(got, expected);
        drop((sub, publisher, node));
        remove_domain(&domain);
    }
}
