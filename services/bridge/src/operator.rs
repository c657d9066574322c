//! The operator's side of the bridge: the RPC and status queryables, and the
//! status, state and faults publications.
//!
//! Requests are decoded and checked here (`policy`) before anything reaches
//! the cell. The supervisor answers them over the cell's own RPC, as it
//! answers `cellctl`; abort and disable go over the stop line, which no number
//! of other clients can block. A malformed query gets an error reply and
//! changes nothing.

use crate::policy::{self, Grant};
use crate::relay::Counters;
use anyhow::{anyhow, Result};
use cell_shared::config::Privilege;
use cell_shared::ipc::{self, CellNode, RpcClient};
use cell_shared::remote::{self, FaultEvent, StateEvent};
use cell_shared::rpc::{self, CellStatus, Request, Response};
use cell_shared::stopline::{self, Stop};
use std::time::{Duration, Instant};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Publisher;
use zenoh::query::{Query, Queryable};
use zenoh::{Session, Wait};

/// How long the supervisor may take to answer one forwarded request.
const CALL_TIMEOUT: Duration = Duration::from_secs(10);
/// A status poll gives up sooner: it must not hold up the queries behind it.
const STATUS_TIMEOUT: Duration = Duration::from_secs(1);
/// How often the queryables are looked at.
const POLL: Duration = Duration::from_millis(2);
/// The longest sleep while no query comes: an idle bridge wakes rarely, and
/// a query after a quiet spell waits at most this long.
const POLL_IDLE: Duration = Duration::from_millis(50);

pub struct Options {
    pub domain: String,
    /// The config file, named in refusals.
    pub config: String,
    pub status_period: Duration,
}

/// What the bridge has answered, for its own status and summary.
#[derive(Debug, Default, Clone, Copy)]
pub struct Answered {
    pub requests: u64,
    pub refused: u64,
    pub malformed: u64,
    pub status_published: u64,
}

/// One session's queryables and publications, and what its endpoint grants.
struct Ports {
    grant: Grant,
    rpc: Queryable<FifoChannelHandler<Query>>,
    status_query: Queryable<FifoChannelHandler<Query>>,
    bridge_query: Queryable<FifoChannelHandler<Query>>,
    status: Publisher<'static>,
    state: Publisher<'static>,
    faults: Publisher<'static>,
}

fn declare(session: &Session, grant: Grant, domain: &str) -> Result<Ports> {
    let q = |what: &str| {
        session
            .declare_queryable(remote::key(domain, what))
            .wait()
            .map_err(|e| anyhow!("zenoh queryable {what}: {e}"))
    };
    let p = |what: &str| {
        session
            .declare_publisher(remote::key(domain, what))
            .wait()
            .map_err(|e| anyhow!("zenoh publisher {what}: {e}"))
    };
    Ok(Ports {
        grant,
        rpc: q("rpc")?,
        status_query: q("status")?,
        bridge_query: q("bridge")?,
        status: p("status")?,
        state: p("state")?,
        faults: p("faults")?,
    })
}

struct Operator<'a> {
    opts: &'a Options,
    node: CellNode,
    client: Option<RpcClient>,
    latest: Option<CellStatus>,
    /// `latest` as the JSON it is published and answered with.
    latest_json: Option<Vec<u8>>,
    /// Why the newest status poll failed.
    unavailable: String,
    answered: Answered,
}

impl Operator<'_> {
    /// One request to the supervisor over the cell's RPC; the connection is
    /// made on first use and again after a failure (a restarted supervisor).
    fn forward(&mut self, req: &Request, timeout: Duration) -> Result<Response, String> {
        let bytes = rpc::encode(req).map_err(|e| e.to_string())?;
        let client = match self.client.take() {
            Some(c) => c,
            None => RpcClient::connect(&self.node).map_err(|e| e.to_string())?,
        };
        let answer = client.call(&bytes, timeout).map_err(|e| e.to_string())?;
        self.client = Some(client);
        rpc::decode(&answer).map_err(|e| e.to_string())
    }

    /// The answer to one remote request.
    fn answer(&mut self, req: &Request, grant: &Grant) -> Response {
        self.answered.requests += 1;
        if let Err(refusal) = policy::check(req, grant, &self.opts.config) {
            self.answered.refused += 1;
            return Response::Error(refusal);
        }
        let stop = match req {
            Request::Abort => Some(Stop::Abort),
            Request::Disable => Some(Stop::Disable),
            _ => None,
        };
        let result = match stop {
            Some(s) => match stopline::send(&self.opts.domain, s, Duration::from_secs(5)) {
                Ok(Ok(msg)) => Ok(Response::Done(msg)),
                Ok(Err(refusal)) => Ok(Response::Error(refusal)),
                Err(e) => Err(e.to_string()),
            },
            None => self.forward(req, CALL_TIMEOUT),
        };
        result.unwrap_or_else(Response::Error)
    }

    /// Answers one RPC query; returns whether it was a command that may
    /// change the cell's state (not a status or job report).
    fn serve_rpc(&mut self, query: &Query, grant: &Grant) -> bool {
        let decoded = match query.payload() {
            None => {
                Err("an empty query: a bincode cell_shared::rpc::Request is expected".to_string())
            }
            Some(p) => {
                rpc::decode::<Request>(&p.to_bytes()).map_err(|e| format!("malformed request: {e}"))
            }
        };
        let (sent, command) = match decoded {
            Ok(req) => {
                let response = self.answer(&req, grant);
                let sent = rpc::encode(&response)
                    .map_err(|e| e.to_string())
                    .and_then(|b| {
                        query
                            .reply(remote::key(&self.opts.domain, "rpc"), b)
                            .wait()
                            .map_err(|e| e.to_string())
                    });
                (sent, policy::changes_state(&req))
            }
            Err(e) => {
                self.answered.malformed += 1;
                (query.reply_err(e).wait().map_err(|e| e.to_string()), false)
            }
        };
        if let Err(e) = sent {
            eprintln!("cell-bridge: warning: a reply was not sent: {e}");
        }
        command
    }

    /// Replies carry the cell's own key, not the query's (`cells/*/status`):
    /// zenoh consolidates replies by key, and one per cell must come back.
    fn serve_status(&self, query: &Query) {
        let r = match &self.latest_json {
            Some(b) => query
                .reply(remote::key(&self.opts.domain, "status"), b.clone())
                .wait(),
            None => query.reply_err(self.unavailable.clone()).wait(),
        };
        if let Err(e) = r {
            eprintln!("cell-bridge: warning: a status reply was not sent: {e}");
        }
    }

    /// Polls the status; publishes it, and the state and faults that
    /// changed, on every session.
    fn poll_status(&mut self, all: &[Ports]) {
        let s = match self.forward(&Request::Status, STATUS_TIMEOUT) {
            Ok(Response::Status(s)) => s,
            Ok(other) => {
                self.unavailable = format!("unexpected answer from the supervisor: {other:?}");
                (self.latest, self.latest_json) = (None, None);
                return;
            }
            Err(e) => {
                self.unavailable = e;
                (self.latest, self.latest_json) = (None, None);
                return;
            }
        };
        let state = |s: &CellStatus| (s.state, s.reason.clone(), s.job_id);
        let changed = self.latest.as_ref().map(state) != Some(state(&s));
        let new_fault = !s.reason.is_empty()
            && (self.latest.as_ref().map(|l| (&l.reason, l.hal.fault))
                != Some((&s.reason, s.hal.fault)));
        let put = |p: fn(&Ports) -> &Publisher<'static>, v: &[u8]| {
            for ports in all {
                let _ = p(ports).put(v.to_vec()).wait();
            }
        };
        self.latest_json = serde_json::to_vec(&s).ok();
        if let Some(b) = &self.latest_json {
            put(|p| &p.status, b);
            self.answered.status_published += 1;
        }
        if changed {
            if let Ok(v) = serde_json::to_vec(&StateEvent::of(&s)) {
                put(|p| &p.state, &v);
            }
        }
        if new_fault {
            if let Ok(v) = serde_json::to_vec(&FaultEvent::of(&s)) {
                put(|p| &p.faults, &v);
            }
        }
        self.latest = Some(s);
    }
}

/// Serves every session with what its endpoint grants until `stop()`;
/// returns what was answered.
pub fn run(
    sessions: &[(&Session, Grant)],
    opts: &Options,
    counters: &Counters,
    stop: &dyn Fn() -> bool,
) -> Result<Answered> {
    let all = sessions
        .iter()
        .map(|(session, grant)| declare(session, grant.clone(), &opts.domain))
        .collect::<Result<Vec<_>>>()?;
    let node = ipc::node_in(
        &opts.domain,
        &format!("cell-bridge-rpc-{}", std::process::id()),
        false,
    )?;
    let mut op = Operator {
        opts,
        node,
        client: None,
        latest: None,
        latest_json: None,
        unavailable: format!(
            "no status from the supervisor of domain '{}' yet",
            opts.domain
        ),
        answered: Answered::default(),
    };
    let mut next_status = Instant::now();
    let mut poll = cell_shared::rt::PollSleep::new(POLL, POLL_IDLE);
    while !stop() {
        let mut served = false;
        for ports in &all {
            while let Ok(Some(q)) = ports.rpc.try_recv() {
                served = true;
                if op.serve_rpc(&q, &ports.grant) {
                    // Publish what the command changed at once.
                    next_status = Instant::now();
                }
            }
        }
        if Instant::now() >= next_status {
            op.poll_status(&all);
            next_status = Instant::now() + opts.status_period;
        }
        for ports in &all {
            while let Ok(Some(q)) = ports.status_query.try_recv() {
                served = true;
                op.serve_status(&q);
            }
            while let Ok(Some(q)) = ports.bridge_query.try_recv() {
                served = true;
                let mut v = counters.to_json();
                v["requests"] = op.answered.requests.into();
                v["refused"] = op.answered.refused.into();
                v["malformed"] = op.answered.malformed.into();
                v["allow_control"] = (ports.grant.may == Privilege::Control).into();
                v["may"] = ports.grant.may.name().into();
                v["rule"] = ports.grant.rule_name().into();
                let _ = q
                    .reply(remote::key(&opts.domain, "bridge"), v.to_string())
                    .wait();
            }
        }
        // The status poll is due at its own rate: sleep past it no longer.
        let due = next_status.saturating_duration_since(Instant::now());
        std::thread::sleep(poll.next(served).min(due.max(POLL)));
    }
    Ok(op.answered)
}
