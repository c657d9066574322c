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

use iceoryx2::port::publisher::{Publisher, PublisherCreateError};

use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};

use iceoryx2::prelude::*;

use std::fmt::Debug;

mod domain;
mod rpc;

pub use domain::*;
pub use rpc::*;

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
pub(crate) fn taken(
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
    with_dead_swept(
        node,
        || f.publisher_builder().max_loaned_samples(2).create(),
        |e| matches!(e, PublisherCreateError::ExceedsMaxSupportedPublishers),
    )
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
    let build = || {
        let b = f.subscriber_builder();
        match buffer {
            Some(n) => b.buffer_size(n.min(spec.qos.buffer)),
            None => b,
        }
        .create()
    };
    with_dead_swept(node, build, |e| {
        matches!(e, SubscriberCreateError::ExceedsMaxSupportedSubscribers)
    })
    .map_err(|e| IpcError::Port {
        port: "subscriber",
        channel: spec.name.into(),
        detail: format!("{e:?}"),
    })
}

/// `create()`, and once more after a sweep of dead nodes when the service is
/// full (`full`): a crashed process's ports hold their slots until someone
/// sweeps, and the supervisor sweeps only every few seconds.
pub(crate) fn with_dead_swept<T, E>(
    node: &CellNode,
    create: impl Fn() -> Result<T, E>,
    full: impl Fn(&E) -> bool,
) -> Result<T, E> {
    match create() {
        Err(e) if full(&e) => {
            let _ = node.try_cleanup_dead_nodes();
            create()
        }
        other => other,
    }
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

/// A contract channel's service if it exists; opening it creates no port.
fn opened<T: Payload + Debug + ZeroCopySend>(
    node: &CellNode,
    spec: &Spec<T>,
) -> Option<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>> {
    let name = ServiceName::new(spec.name).ok()?;
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .open()
        .ok()
}

/// Live publisher and subscriber counts of a contract channel, `None` when the
/// service does not exist. Opening a service creates no port, so this never
/// touches a publisher's send path.
pub fn port_counts<T: Payload + Debug + ZeroCopySend>(
    node: &CellNode,
    spec: &Spec<T>,
) -> Option<(usize, usize)> {
    let f = opened(node, spec)?;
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
    let f = opened(node, spec)?;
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
