//! Where a command goes and how: the local cell's supervisor over iceoryx2
//! RPC (one connection per process, kept), or a cell on a zenoh network
//! through its bridge.

use crate::cli::{Cli, Cmd};
use crate::Failure;
use anyhow::{anyhow, Result};
use cell_shared::ipc::{self, CallError, CellNode};
use cell_shared::process::Process;
use cell_shared::remote::Remote;
use cell_shared::rpc::{self, Request, Response};
use std::cell::RefCell;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Where the commands go: the cell of this machine's `CELL_DOMAIN`, or a
/// cell on a zenoh network.
pub(crate) enum Target {
    Local,
    Remote {
        endpoint: String,
        cell: Option<String>,
        zenoh_config: Option<PathBuf>,
    },
}

impl Target {
    pub(crate) fn of(cli: &Cli) -> Result<Target, Failure> {
        let usage = |m: String| Failure {
            code: 2,
            error: anyhow!(m),
        };
        let Some(endpoint) = cli.remote.clone() else {
            if cli.cell.is_some() || cli.zenoh_config.is_some() {
                return Err(usage(
                    "--cell and --zenoh-config go with --remote ENDPOINT".into(),
                ));
            }
            if matches!(cli.cmd, Cmd::Fleet { .. }) {
                return Err(usage(
                    "fleet lists the cells of a zenoh network: give --remote ENDPOINT (e.g. tcp/127.0.0.1:7447)".into(),
                ));
            }
            return Ok(Target::Local);
        };
        let remote_ok = matches!(
            cli.cmd,
            Cmd::Fleet { .. }
                | Cmd::Monitor
                | Cmd::Status { .. }
                | Cmd::Run(_)
                | Cmd::Job { .. }
                | Cmd::Switch { .. }
                | Cmd::Enable
                | Cmd::Disable
                | Cmd::Abort
                | Cmd::Clock { .. }
        );
        if !remote_ok {
            return Err(usage(
                "over --remote: fleet, monitor, status, run, job, switch, enable, disable, abort and clock; \
                 run the others on the cell's host"
                    .into(),
            ));
        }
        if cli.cell.is_none() && !matches!(cli.cmd, Cmd::Fleet { .. }) {
            return Err(usage(format!(
                "--remote needs --cell NAME (`cellctl --remote {endpoint} fleet` lists the cells)"
            )));
        }
        if let Some(c) = &cli.cell {
            cell_shared::remote::check_cell_name(c).map_err(|e| usage(e.to_string()))?;
        }
        Ok(Target::Remote {
            endpoint,
            cell: cli.cell.clone(),
            zenoh_config: cli.zenoh_config.clone(),
        })
    }
}

/// A connection the operator commands go over.
pub(crate) enum Link {
    Local(Conn),
    Remote { remote: Remote, cell: String },
}

impl Link {
    pub(crate) fn open(target: &Target) -> Result<Link> {
        match target {
            Target::Local => Ok(Link::Local(node()?)),
            Target::Remote {
                endpoint,
                cell,
                zenoh_config,
            } => Ok(Link::Remote {
                remote: Remote::connect(endpoint, cell.as_deref(), zenoh_config.as_deref())?,
                cell: cell.clone().unwrap_or_default(),
            }),
        }
    }

    pub(crate) fn call(&self, req: &Request) -> Result<Response> {
        match self {
            Link::Local(conn) => call(conn, req),
            Link::Remote { remote, cell } => Ok(remote.call(cell, req, Duration::from_secs(15))?),
        }
    }
}

/// The process's node and its one RPC connection, made on first use and kept
/// (a `--wait` loop asks many times; each new client is a connection set-up).
pub(crate) struct Conn {
    // Declared first: dropped before the node it belongs to.
    client: RefCell<Option<ipc::RpcClient>>,
    pub(crate) node: CellNode,
}

impl std::ops::Deref for Conn {
    type Target = CellNode;
    fn deref(&self) -> &CellNode {
        &self.node
    }
}

/// The cell's processes that have a node in the domain, by what they are.
pub(crate) fn cell_processes(domain: &str) -> Result<Vec<Process>> {
    let nodes = ipc::live_nodes(domain)?;
    Ok(Process::CELL
        .into_iter()
        .filter(|p| nodes.iter().any(|n| n == p.name()))
        .collect())
}

/// A node of the domain, made only when a cell runs there: a command against
/// an empty domain leaves nothing behind.
pub(crate) fn node() -> Result<Conn> {
    let domain = ipc::domain()?;
    if cell_processes(&domain)?.is_empty() {
        return Err(CallError::NoCell(domain).into());
    }
    Ok(Conn {
        client: RefCell::new(None),
        node: ipc::node(&format!("cellctl-{}", std::process::id()), true)?,
    })
}

/// Connecting to a supervisor whose client slots are all taken is retried
/// this long: `cellctl` clients hold theirs only for a moment.
pub(crate) const BUSY_RETRY: Duration = Duration::from_secs(3);

pub(crate) fn connect(conn: &Conn) -> Result<ipc::RpcClient> {
    let t0 = Instant::now();
    loop {
        match ipc::RpcClient::connect(&conn.node) {
            Ok(c) => return Ok(c),
            Err(CallError::Busy(_)) if t0.elapsed() < BUSY_RETRY => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(CallError::NoCell(domain)) => {
                let up = cell_processes(&domain)?;
                if up.is_empty() {
                    return Err(CallError::NoCell(domain).into());
                }
                return Err(CallError::NoSupervisor {
                    domain,
                    up: Process::names(&up, " and "),
                }
                .into());
            }
            Err(e) => return Err(e.into()),
        }
    }
}

pub(crate) fn call(conn: &Conn, req: &Request) -> Result<Response> {
    let bytes = rpc::encode(req)?;
    let timeout = Duration::from_secs(10);
    let mut client = conn.client.borrow_mut();
    let answer = match client.as_ref() {
        Some(c) => c.call(&bytes, timeout)?,
        None => {
            let c = connect(conn)?;
            let answer = c.call(&bytes, timeout)?;
            *client = Some(c);
            answer
        }
    };
    Ok(rpc::decode(&answer)?)
}

pub(crate) fn is_no_supervisor(e: &anyhow::Error) -> bool {
    e.chain().any(|e| {
        e.downcast_ref::<CallError>()
            .is_some_and(|e| matches!(e, CallError::NoSupervisor { .. }))
    })
}
