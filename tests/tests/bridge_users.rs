//! The shipped bridge listens on its user's owner-only Unix socket: the
//! cell's own user operates it with `--remote local`, another user of the
//! host reaches nothing, and plain loopback TCP (open to every user) is
//! refused unless the config accepts that by name.

use cell_tests::{bin_dir, Cell};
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

#[test]
fn access_rules_give_another_user_what_the_config_names_and_no_more() {
    use std::os::unix::fs::PermissionsExt;
    let mut cell = Cell::start("bridgeaccess");
    // Sockets others may reach need directories that let them through.
    let shared = std::path::PathBuf::from(format!("/tmp/cell-access-{}", std::process::id()));
    std::fs::create_dir_all(&shared).unwrap();
    std::fs::set_permissions(&shared, std::fs::Permissions::from_mode(0o777)).unwrap();
    let watch = format!("unixsock-stream/{}/watch.sock", shared.display());
    let stop = format!("unixsock-stream/{}/stop.sock", shared.display());
    let mut text = std::fs::read_to_string(&cell.config).unwrap();
    text.push_str(&format!(
        "\n[[bridge.access]]\nlisten = \"{watch}\"\nmay = \"watch\"\nwho = \"anyone\"\n\
         \n[[bridge.access]]\nlisten = \"{stop}\"\nmay = \"stop\"\nwho = \"group:{}\"\n",
        nobodys_group()
    ));
    std::fs::write(&cell.config, text).unwrap();
    cell.bridge("local");
    let mode = |name: &str| {
        std::fs::metadata(shared.join(name))
            .unwrap()
            .permissions()
            .mode()
            & 0o777
    };
    assert_eq!((mode("watch.sock"), mode("stop.sock")), (0o666, 0o660));
    let d = cell.domain.clone();

    // Watch: status and telemetry, a named refusal for disable.
    let out = as_nobody(
        &cell,
        "cellctl",
        &["--remote", &watch, "--cell", &d, "status", "--json"],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = as_nobody(
        &cell,
        "cellctl",
        &["--remote", &watch, "--cell", &d, "disable"],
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
    let mcap = shared.join("watched.mcap");
    let out = as_nobody(
        &cell,
        "cell-logger",
        &[
            "--remote",
            &watch,
            "--cell",
            &d,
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

    // Stop, for nobody's group: disable works, enable is refused by name.
    let out = as_nobody(
        &cell,
        "cellctl",
        &["--remote", &stop, "--cell", &d, "enable"],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("bridge.access[1]")
            && err.contains("needs may = \"control\""),
        "{err}"
    );
    let out = as_nobody(
        &cell,
        "cellctl",
        &["--remote", &stop, "--cell", &d, "disable"],
    );
    assert!(
        out.status.success(),
        "disable through stop.sock: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    cell.wait_until("the drives off", Duration::from_secs(10), |s| {
        !s.hal.drives_enabled
    });
    // The owner's own socket keeps what bridge.listen grants (stop), and the
    // operator at the cell enables again.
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
    drop(cell);
    let _ = std::fs::remove_dir_all(&shared);
}

#[test]
fn a_shared_socket_behind_a_closed_directory_stops_the_bridge_by_name() {
    let cell = Cell::start("bridgeclosed");
    use std::os::unix::fs::PermissionsExt;
    let closed = cell.dir.join("closed");
    std::fs::create_dir_all(&closed).unwrap();
    std::fs::set_permissions(&closed, std::fs::Permissions::from_mode(0o700)).unwrap();
    let mut text = std::fs::read_to_string(&cell.config).unwrap();
    text.push_str(&format!(
        "\n[[bridge.access]]\nlisten = \"unixsock-stream/{}/watch.sock\"\nmay = \"watch\"\nwho = \"anyone\"\n",
        closed.display()
    ));
    std::fs::write(&cell.config, text).unwrap();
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
