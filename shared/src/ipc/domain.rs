//! A cell's domain: its name, its owner-only iceoryx2 root and config, the
//! checks that keep another user's files out, and its nodes.

use super::{CellNode, IpcError};
use iceoryx2::config::Config;
use iceoryx2::prelude::*;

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
