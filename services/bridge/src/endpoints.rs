//! The bridge's endpoints, each with what it grants.
//!
//! `bridge.listen` and the fleet (`connect`) share one zenoh router
//! session. Each `[[bridge.access]]` rule gets a session of its own that
//! listens on its one endpoint and joins nothing, so a query that arrives on
//! it came through that endpoint: the endpoint is the client's identity.
//! Who reaches a Unix socket is set by its file mode (the rule's `who`), who
//! gets through a `tls/` endpoint by the CA that signed the client's
//! certificate (the rule's `tls_root_ca`).

use crate::policy::Grant;
use anyhow::{anyhow, bail, Context, Result};
use cell_shared::config::{BridgeSection, SocketUsers};
use cell_shared::remote::{self, RouterSetup};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use zenoh::{Session, Wait};

/// One open endpoint (or, for `bridge.listen`, several) and its grant.
pub struct Endpoint {
    pub session: Session,
    pub grant: Grant,
}

/// A `tls_*` path of `[bridge]`, relative to the config file's directory.
fn beside(config: &Path, file: &str) -> PathBuf {
    let p = PathBuf::from(file);
    if p.is_absolute() {
        p
    } else {
        config.parent().unwrap_or(Path::new(".")).join(p)
    }
}

/// (CA, certificate, key) for a session, when TLS is configured: `ca`
/// overrides `bridge.tls_root_ca`.
fn tls_files(config: &Path, b: &BridgeSection, ca: &str) -> Result<Option<[PathBuf; 3]>> {
    let Some(names) = b.tls_names(ca) else {
        return Ok(None);
    };
    let files = names.map(|f| beside(config, f));
    for f in &files {
        anyhow::ensure!(
            f.is_file(),
            "bridge TLS file {} does not exist",
            f.display()
        );
    }
    Ok(Some(files))
}

fn open_router(
    listen: &[String],
    connect: &[String],
    tls: Option<&[PathBuf; 3]>,
) -> Result<Session> {
    let zconfig = remote::router_config(&RouterSetup {
        listen,
        connect,
        tls: tls.map(|[ca, c, k]| (ca.as_path(), c.as_path(), k.as_path())),
    })?;
    zenoh::open(zconfig)
        .wait()
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("opening the zenoh router on {}", listen.join(", ")))
}

/// Opens `bridge.listen` (with the fleet) and every access rule's endpoint.
pub fn open(config: &Path, b: &BridgeSection, domain: &str) -> Result<Vec<Endpoint>> {
    // An access rule cannot be `local` (the config refuses it).
    if b.listen.iter().any(|e| e == remote::LOCAL) {
        remote::ensure_socket_dir()?;
    }
    let listen = b
        .listen
        .iter()
        .map(|e| remote::endpoint(e, Some(domain)))
        .collect::<Result<Vec<_>, _>>()?;
    let tcp: Vec<String> = listen
        .iter()
        .chain(b.access.iter().map(|r| &r.listen))
        .filter(|e| e.starts_with("tcp/"))
        .cloned()
        .collect();
    if b.loopback_tcp && !tcp.is_empty() {
        eprintln!(
            "cell-bridge: warning: bridge.loopback_tcp: every user of this host can reach {}",
            tcp.join(", ")
        );
    }
    let main = open_router(&listen, &b.connect, tls_files(config, b, "")?.as_ref())?;
    let mut endpoints = vec![Endpoint {
        session: main,
        grant: Grant {
            may: b.listen_may(),
            rule: None,
            endpoint: listen.join(", "),
        },
    }];
    for (i, rule) in b.access.iter().enumerate() {
        let tls = tls_files(config, b, &rule.tls_root_ca)?;
        let session = open_router(std::slice::from_ref(&rule.listen), &[], tls.as_ref())?;
        if let Some(path) = rule.listen.strip_prefix("unixsock-stream/") {
            let users = rule
                .socket_users()
                .map_err(|e| anyhow!("bridge.access[{i}].who {e}"))?;
            let socket = Path::new(path);
            admit(socket, &users).with_context(|| format!("bridge.access[{i}] ({path})"))?;
        }
        endpoints.push(Endpoint {
            session,
            grant: Grant {
                may: rule.may,
                rule: Some(i),
                endpoint: rule.listen.clone(),
            },
        });
    }
    Ok(endpoints)
}

/// The group id of `name`.
fn group_id(name: &str) -> Result<u32> {
    let c = std::ffi::CString::new(name).map_err(|_| anyhow!("group name {name:?} has a NUL"))?;
    // SAFETY: getgrnam reads a NUL-terminated name; the result is read at
    // once, before another call could overwrite it.
    let g = unsafe { libc::getgrnam(c.as_ptr()) };
    if g.is_null() {
        bail!("there is no group '{name}' on this host (getent group {name})");
    }
    // SAFETY: non-null, from getgrnam just above.
    Ok(unsafe { (*g).gr_gid })
}

/// Gives the socket the mode (and group) that lets `users` connect, and
/// checks that they can reach it through its directories. The process's
/// umask keeps it owner-only until here.
fn admit(socket: &Path, users: &SocketUsers) -> Result<()> {
    let t0 = Instant::now();
    while !socket.exists() {
        if t0.elapsed() > Duration::from_secs(2) {
            bail!("zenoh made no socket at {}", socket.display());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let (mode, gid) = match users {
        SocketUsers::Owner => (0o600, None),
        SocketUsers::Group(g) => (0o660, Some(group_id(g)?)),
        SocketUsers::Anyone => (0o666, None),
    };
    if let Some(gid) = gid {
        std::os::unix::fs::chown(socket, None, Some(gid))
            .with_context(|| format!("giving {} to group id {gid}", socket.display()))?;
    }
    std::fs::set_permissions(socket, std::fs::Permissions::from_mode(mode))
        .with_context(|| format!("chmod {mode:o} {}", socket.display()))?;
    if *users == SocketUsers::Owner {
        return Ok(());
    }
    for dir in socket.ancestors().skip(1) {
        let m = std::fs::metadata(dir).with_context(|| format!("reading {}", dir.display()))?;
        let bits = m.permissions().mode();
        let through = bits & 0o001 != 0 || (gid == Some(m.gid()) && bits & 0o010 != 0);
        if !through {
            bail!(
                "{} (mode {:o}) does not let {} through to the socket: chmod {} it, or put the socket elsewhere",
                dir.display(),
                bits & 0o777,
                match users {
                    SocketUsers::Group(g) => format!("group {g}"),
                    _ => "other users".into(),
                },
                if gid.is_some() { "g+x" } else { "o+x" }
            );
        }
    }
    Ok(())
}
