//! The stop line: `abort` and `disable` on a Unix datagram socket beside the
//! domain's iceoryx2 files, so that stopping the robot never waits for a
//! free slot of the operator RPC (iceoryx2 serves a fixed number of clients,
//! and idle ones keep theirs).
//!
//! A datagram socket has no connections to run out of: every sender gets its
//! turn. The socket lives in this user's owner-only iceoryx2 root
//! (`ipc::root_dir`), so only the cell's own user can reach it. A request is
//! one word; the answer, to the sender's own socket, is `ok: <message>` or
//! `error: <message>`.

use std::io;
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// What the stop line carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// Stop the running job; the controller holds position.
    Abort,
    /// Switch the drives off.
    Disable,
}

impl Stop {
    fn word(self) -> &'static str {
        match self {
            Stop::Abort => "abort",
            Stop::Disable => "disable",
        }
    }

    fn parse(bytes: &[u8]) -> Option<Stop> {
        match bytes {
            b"abort" => Some(Stop::Abort),
            b"disable" => Some(Stop::Disable),
            _ => None,
        }
    }
}

/// Requests taken per `poll`, so that a flood cannot hold up the caller's loop.
const PER_POLL: usize = 64;

fn path(domain: &str) -> PathBuf {
    crate::ipc::root_dir().join(format!("{}stop.sock", crate::ipc::prefix(domain)))
}

#[derive(Debug, thiserror::Error)]
pub enum StopError {
    #[error("no supervisor listens on the stop line of domain '{0}'")]
    NoSupervisor(String),
    #[error("the supervisor of domain '{0}' did not answer on the stop line within {1:?}")]
    Timeout(String, Duration),
    #[error("the stop line of domain '{domain}': {source}")]
    Io { domain: String, source: io::Error },
}

/// The supervisor's end.
pub struct StopLine {
    sock: UnixDatagram,
    path: PathBuf,
}

impl StopLine {
    /// Binds the domain's stop line, replacing a socket left by a dead
    /// supervisor (the caller holds the domain: a second supervisor of it
    /// would not have got this far).
    pub fn bind(domain: &str) -> io::Result<StopLine> {
        use std::os::unix::fs::PermissionsExt;
        let path = path(domain);
        let _ = std::fs::remove_file(&path);
        let sock = UnixDatagram::bind(&path)?;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))?;
        sock.set_nonblocking(true)?;
        Ok(StopLine { sock, path })
    }

    /// Carries out the waiting requests with `handle` and answers each.
    /// Never blocks.
    pub fn poll(&self, mut handle: impl FnMut(Stop) -> Result<String, String>) {
        let mut buf = [0u8; 64];
        for _ in 0..PER_POLL {
            let Ok((n, from)) = self.sock.recv_from(&mut buf) else {
                return;
            };
            let answer = match Stop::parse(&buf[..n]) {
                Some(stop) => match handle(stop) {
                    Ok(m) => format!("ok: {m}"),
                    Err(e) => format!("error: {e}"),
                },
                None => "error: unknown request (abort or disable)".to_string(),
            };
            if let Some(p) = from.as_pathname() {
                let _ = self.sock.send_to(answer.as_bytes(), p);
            }
        }
    }
}

impl Drop for StopLine {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Sends `stop` to the supervisor of `domain` and waits for its answer:
/// `Ok(message)` when it was carried out, `Err` with the refusal otherwise.
pub fn send(
    domain: &str,
    stop: Stop,
    timeout: Duration,
) -> Result<Result<String, String>, StopError> {
    let io_err = |source| StopError::Io {
        domain: domain.into(),
        source,
    };
    let target = path(domain);
    if !target.exists() {
        return Err(StopError::NoSupervisor(domain.into()));
    }
    let nonce = crate::rt::now_ns();
    let own = crate::ipc::root_dir().join(format!(
        "{}stop-{}-{nonce}.sock",
        crate::ipc::prefix(domain),
        std::process::id()
    ));
    let sock = UnixDatagram::bind(&own).map_err(io_err)?;
    let result = (|| {
        match sock.send_to(stop.word().as_bytes(), &target) {
            Ok(_) => crate::doorbell::ring_once(domain, crate::doorbell::Side::Operator),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::ConnectionRefused | io::ErrorKind::NotFound
                ) =>
            {
                return Err(StopError::NoSupervisor(domain.into()));
            }
            Err(e) => return Err(io_err(e)),
        }
        let t0 = Instant::now();
        let mut buf = [0u8; 1024];
        loop {
            let left = timeout.saturating_sub(t0.elapsed());
            if left.is_zero() {
                return Err(StopError::Timeout(domain.into(), timeout));
            }
            sock.set_read_timeout(Some(left)).map_err(io_err)?;
            match sock.recv(&mut buf) {
                Ok(n) => {
                    let text = String::from_utf8_lossy(&buf[..n]).into_owned();
                    return Ok(match text.strip_prefix("ok: ") {
                        Some(m) => Ok(m.to_string()),
                        None => Err(text.strip_prefix("error: ").unwrap_or(&text).to_string()),
                    });
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                    ) =>
                {
                    continue
                }
                Err(e) => return Err(io_err(e)),
            }
        }
    })();
    let _ = std::fs::remove_file(&own);
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stop_is_carried_out_and_answered() {
        let domain = format!("stoptest{}", std::process::id());
        let line = StopLine::bind(&domain).unwrap();
        let server = std::thread::spawn(move || {
            let t0 = Instant::now();
            let mut seen = Vec::new();
            while seen.len() < 2 && t0.elapsed() < Duration::from_secs(5) {
                line.poll(|s| {
                    seen.push(s);
                    match s {
                        Stop::Abort => Ok("aborted".into()),
                        Stop::Disable => Err("no".into()),
                    }
                });
                std::thread::sleep(Duration::from_millis(1));
            }
            seen
        });
        let t = Duration::from_secs(5);
        assert_eq!(send(&domain, Stop::Abort, t).unwrap(), Ok("aborted".into()));
        assert_eq!(send(&domain, Stop::Disable, t).unwrap(), Err("no".into()));
        assert_eq!(server.join().unwrap(), vec![Stop::Abort, Stop::Disable]);
        assert!(matches!(
            send(&domain, Stop::Abort, t),
            Err(StopError::NoSupervisor(_))
        ));
    }
}
