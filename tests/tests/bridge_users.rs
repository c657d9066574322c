//! The shipped bridge listens on its user's owner-only Unix socket: the
//! cell's own user operates it with `--remote local`, another user of the
//! host reaches nothing, and plain loopback TCP (open to every user) is
//! refused unless the config accepts that by name.

use cell_tests::{bin_dir, Cell};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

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
    assert!(
        s.hal.drives_enabled,
        "another user's disable got through: {s}"
    );
    let m = std::fs::metadata(socket.parent().unwrap()).unwrap();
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

/// The name of the group with id 65534 (nobody's), from /etc/group.
fn nobodys_group() -> String {
    std::fs::read_to_string("/etc/group")
        .unwrap()
        .lines()
        .find_map(|l| {
            let f: Vec<&str> = l.split(':').collect();
            (f.len() > 2 && f[2] == "65534").then(|| f[0].to_string())
        })
        .expect("a group with id 65534")
}

/// Appends `extra` (TOML) to the cell's config file.
fn append_to_config(cell: &Cell, extra: &str) {
    let mut text = std::fs::read_to_string(&cell.config).unwrap();
    text.push_str(extra);
    std::fs::write(&cell.config, text).unwrap();
}

/// Sockets others may reach need directories that let them through.
fn directory_open_to_everyone() -> PathBuf {
    let shared = PathBuf::from(format!("/tmp/cell-access-{}", std::process::id()));
    std::fs::create_dir_all(&shared).unwrap();
    std::fs::set_permissions(&shared, std::fs::Permissions::from_mode(0o777)).unwrap();
    shared
}

fn socket_mode(dir: &Path, name: &str) -> u32 {
    std::fs::metadata(dir.join(name))
        .unwrap()
        .permissions()
        .mode()
        & 0o777
}

/// Watch: status and telemetry, a named refusal for disable.
fn assert_watch_socket_lets_nobody_only_watch(cell: &Cell, watch: &str) {
    let d = cell.domain.as_str();
    let out = as_nobody(
        cell,
        "cellctl",
        &["--remote", watch, "--cell", d, "status", "--json"],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = as_nobody(
        cell,
        "cellctl",
        &["--remote", watch, "--cell", d, "disable"],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "a watcher disabled the drives: {err}"
    );
    assert!(
        err.contains("bridge.access[0]")
            && err.contains("may = \"watch\"")
            && err.contains("needs may = \"stop\""),
        "{err}"
    );
    let s = cell.status();
    assert!(
        s.hal.drives_enabled,
        "disable through watch.sock got through: {s}"
    );
}

fn assert_nobodys_logger_records_telemetry_through(cell: &Cell, watch: &str, shared: &Path) {
    let mcap = shared.join("watched.mcap");
    let out = as_nobody(
        cell,
        "cell-logger",
        &[
            "--remote",
            watch,
            "--cell",
            &cell.domain,
            "--duration",
            "1",
            "--wait",
            "10",
            "--out",
            mcap.to_str().unwrap(),
        ],
    );
    assert!(
        out.status.success(),
        "logger as nobody on watch.sock: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary = String::from_utf8_lossy(&out.stdout);
    let telemetry = summary
        .lines()
        .find(|l| l.starts_with("cell/controller/telemetry"))
        .unwrap_or_default();
    assert!(
        telemetry.contains("samples=") && !telemetry.contains("samples=0 "),
        "no telemetry reached another user's logger: {summary}"
    );
}

/// Stop, for nobody's group: disable works, enable is refused by name.
fn assert_stop_socket_lets_nobodys_group_only_stop(cell: &Cell, stop: &str) {
    let d = cell.domain.as_str();
    let out = as_nobody(cell, "cellctl", &["--remote", stop, "--cell", d, "enable"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("bridge.access[1]")
            && err.contains("needs may = \"control\""),
        "{err}"
    );
    let out = as_nobody(cell, "cellctl", &["--remote", stop, "--cell", d, "disable"]);
    assert!(
        out.status.success(),
        "disable through stop.sock: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    cell.wait_until("the drives off", Duration::from_secs(10), |s| {
        !s.hal.drives_enabled
    });
}

/// The owner's own socket keeps what bridge.listen grants (stop), and the
/// operator at the cell enables again.
fn assert_owner_still_stops_and_operator_enables(cell: &Cell) {
    let out = cell.remote("local", &["abort"]);
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no job"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = cell.cellctl(&["enable"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn access_rules_give_another_user_what_the_config_names_and_no_more() {
    let mut cell = Cell::start("bridgeaccess");
    let shared = directory_open_to_everyone();
    let watch = format!("unixsock-stream/{}/watch.sock", shared.display());
    let stop = format!("unixsock-stream/{}/stop.sock", shared.display());
    append_to_config(
        &cell,
        &format!(
            "\n[[bridge.access]]\nlisten = \"{watch}\"\nmay = \"watch\"\nwho = \"anyone\"\n\
             \n[[bridge.access]]\nlisten = \"{stop}\"\nmay = \"stop\"\nwho = \"group:{}\"\n",
            nobodys_group()
        ),
    );
    cell.bridge("local");
    assert_eq!(
        (
            socket_mode(&shared, "watch.sock"),
            socket_mode(&shared, "stop.sock")
        ),
        (0o666, 0o660)
    );
    assert_watch_socket_lets_nobody_only_watch(&cell, &watch);
    assert_nobodys_logger_records_telemetry_through(&cell, &watch, &shared);
    assert_stop_socket_lets_nobodys_group_only_stop(&cell, &stop);
    assert_owner_still_stops_and_operator_enables(&cell);
    drop(cell);
    let _ = std::fs::remove_dir_all(&shared);
}

#[test]
fn a_shared_socket_behind_a_closed_directory_stops_the_bridge_by_name() {
    let cell = Cell::start("bridgeclosed");
    let closed = cell.dir.join("closed");
    std::fs::create_dir_all(&closed).unwrap();
    std::fs::set_permissions(&closed, std::fs::Permissions::from_mode(0o700)).unwrap();
    append_to_config(
        &cell,
        &format!(
            "\n[[bridge.access]]\nlisten = \"unixsock-stream/{}/watch.sock\"\nmay = \"watch\"\nwho = \"anyone\"\n",
            closed.display()
        ),
    );
    let out = Command::new(bin_dir().join("cell-bridge"))
        .env("CELL_DOMAIN", &cell.domain)
        .arg("--config")
        .arg(&cell.config)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("bridge.access[0]") && err.contains("o+x"),
        "{err}"
    );
}
