//! The shipped bridge listens on its user's owner-only Unix socket: the
//! cell's own user operates it with `--remote local`, another user of the
//! host reaches nothing, and plain loopback TCP (open to every user) is
//! refused unless the config accepts that by name.

use cell_tests::{bin_dir, Cell};
use std::process::{Command, Output, Stdio};

fn as_nobody(cell: &Cell, bin: &str, args: &[&str]) -> Output {
    Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
        .arg(bin_dir().join(bin))
        .args(args)
        .env("HOME", &cell.dir)
        .env_remove("CELL_DOMAIN")
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

#[test]
fn the_shipped_bridge_answers_its_own_user_only() {
    let mut cell = Cell::start("bridgeusers");
    cell.bridge("local");
    let s = cell.remote("local", &["status", "--json"]);
    assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));

    let socket = cell_shared::remote::local_socket(&cell.domain);
    let endpoint = format!("unixsock-stream/{}", socket.display());
    // Another user, aiming at the socket's path itself.
    for (bin, args) in [
        (
            "cellctl",
            vec!["--remote", &endpoint, "--cell", &cell.domain, "disable"],
        ),
        (
            "cellctl",
            vec!["--remote", &endpoint, "--cell", &cell.domain, "status"],
        ),
        (
            "cellctl",
            vec!["--remote", "local", "--cell", &cell.domain, "status"],
        ),
        (
            "cell-logger",
            vec![
                "--remote",
                &endpoint,
                "--cell",
                &cell.domain,
                "--duration",
                "1",
                "--wait",
                "2",
            ],
        ),
    ] {
        let out = as_nobody(&cell, bin, &args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "{bin} {args:?} as nobody got in: {err}"
        );
        assert!(
            err.contains("cannot reach") || err.contains("no cell named"),
            "{bin} {args:?}: {err}"
        );
    }
    let s = cell.status();
    assert_eq!(
        s["hal"]["drives_enabled"], true,
        "another user's disable got through: {s}"
    );
    let m = std::fs::metadata(socket.parent().unwrap()).unwrap();
    use std::os::unix::fs::PermissionsExt;
    assert_eq!(m.permissions().mode() & 0o777, 0o700);
}

#[test]
fn plain_loopback_tcp_needs_the_config_to_accept_every_user() {
    let port = cell_tests::free_port();
    let cell = Cell::start("bridgetcp");
    let text = std::fs::read_to_string(&cell.config).unwrap().replace(
        r#"listen = ["local"]"#,
        &format!(r#"listen = ["tcp/127.0.0.1:{port}"]"#),
    );
    let bad = cell.dir.join("tcp.toml");
    std::fs::write(&bad, text).unwrap();
    let out = Command::new(bin_dir().join("cell-bridge"))
        .arg("--config")
        .arg(&bad)
        .env("CELL_DOMAIN", &cell.domain)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("bridge.listen[0]")
            && err.contains("every user")
            && err.contains("loopback_tcp"),
        "{err}"
    );
}
