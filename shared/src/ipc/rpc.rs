//! The operator's RPC service: the supervisor's server, and a client that
//! keeps its connection.

use super::{domain, taken, CellNode, IpcError};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::server::ServerCreateError;
use std::fmt::Debug;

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
    /// A client of the supervisor's RPC. With every slot taken it frees
    /// those of crashed clients first (their nodes are dead) and tries once
    /// more: the supervisor's own sweep of dead nodes is slow.
    pub fn connect(node: &CellNode) -> Result<RpcClient, CallError> {
        let domain = domain()?;
        let factory = rpc_factory(node, false).map_err(|_| CallError::NoCell(domain.clone()))?;
        use iceoryx2::service::port_factory::client::ClientCreateError;
        let client = super::with_dead_swept(
            node,
            || {
                factory
                    .client_builder()
                    .initial_max_slice_len(RPC_MAX_REQUEST)
                    .create()
            },
            |e| matches!(e, ClientCreateError::ExceedsMaxSupportedClients),
        )
        .map_err(|e| match e {
            ClientCreateError::ExceedsMaxSupportedClients => CallError::Busy(domain.clone()),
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
