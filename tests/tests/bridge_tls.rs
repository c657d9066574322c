//! A bridge with TLS and client certificates (mutual TLS), on loopback: a
//! client with a certificate from the cell's CA gets in; one without, or
//! one speaking plain TCP, does not.

use cell_tests::{bin_dir, free_port, Cell, Options};
use std::path::{Path, PathBuf};
use std::process::Command;

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .expect("openssl runs (Debian's openssl package)");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A CA, and a certificate it signs for `name` (for localhost and 127.0.0.1).
fn certificates(dir: &Path, names: &[&str]) {
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            "ca-key.pem",
            "-out",
            "ca.pem",
            "-days",
            "2",
            "-subj",
            "/CN=cell-test-ca",
        ],
    );
    std::fs::write(
        dir.join("san.ext"),
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n",
    )
    .unwrap();
    for name in names {
        let (key, csr, pem) = (
            format!("{name}-key.pem"),
            format!("{name}.csr"),
            format!("{name}.pem"),
        );
        openssl(
            dir,
            &[
                "req",
                "-newkey",
                "rsa:2048",
                "-nodes",
                "-keyout",
                &key,
                "-out",
                &csr,
                "-subj",
                "/CN=localhost",
            ],
        );
        openssl(
            dir,
            &[
                "x509",
                "-req",
                "-in",
                &csr,
                "-CA",
                "ca.pem",
                "-CAkey",
                "ca-key.pem",
                "-CAcreateserial",
                "-out",
                &pem,
                "-days",
                "2",
                "-extfile",
                "san.ext",
            ],
        );
    }
}

/// A zenoh client config that trusts the CA in `ca_dir` and, given
/// `cert` (a path without `.pem`), shows that certificate.
fn client_config(ca_dir: &Path, cert: Option<&Path>) -> std::path::PathBuf {
    let ca = ca_dir.join("ca.pem");
    let (file, show) = match cert {
        Some(c) => (
            c.with_extension("json5"),
            format!(
                r#", connect_certificate: "{}.pem", connect_private_key: "{}-key.pem", enable_mtls: true"#,
                c.display(),
                c.display()
            ),
        ),
        None => (ca_dir.join("nocert.json5"), String::new()),
    };
    std::fs::write(
        &file,
        format!(
            r#"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{}"{show} }} }} }} }}"#,
            ca.display()
        ),
    )
    .unwrap();
    file
}

fn remote(cell: &Cell, endpoint: &str, zenoh_config: Option<&Path>) -> std::process::Output {
    remote_cmd(cell, endpoint, zenoh_config, &["status", "--json"])
}

fn remote_cmd(
    cell: &Cell,
    endpoint: &str,
    zenoh_config: Option<&Path>,
    args: &[&str],
) -> std::process::Output {
    let mut c = Command::new(bin_dir().join("cellctl"));
    if let Some(z) = zenoh_config {
        c.arg("--zenoh-config").arg(z);
    }
    c.args(["--remote", endpoint, "--cell", &cell.domain])
        .args(args)
        .env_remove("CELL_DOMAIN")
        .output()
        .unwrap()
}

/// Config edits that move the bridge's only listener to TLS on `port`, with
/// the certificates `certificates` makes in the cell's directory.
fn tls_edits(port: u16) -> Vec<(String, String)> {
    vec![
        (
            r#"listen = ["local"]"#.to_string(),
            format!(r#"listen = ["tls/localhost:{port}"]"#),
        ),
        (
            r#"tls_root_ca = """#.to_string(),
            r#"tls_root_ca = "ca.pem""#.to_string(),
        ),
        (
            r#"tls_certificate = """#.to_string(),
            r#"tls_certificate = "bridge.pem""#.to_string(),
        ),
        (
            r#"tls_private_key = """#.to_string(),
            r#"tls_private_key = "bridge-key.pem""#.to_string(),
        ),
    ]
}

/// A second endpoint for the certificates of a second CA, watch only: returns
/// the watchers' certificate directory and the endpoint.
fn add_watchers_endpoint(cell: &Cell) -> (PathBuf, String) {
    let watchers = cell.dir.join("watchers");
    std::fs::create_dir_all(&watchers).unwrap();
    certificates(&watchers, &["watcher"]);
    let watch_port = free_port();
    let watch_endpoint = format!("tls/localhost:{watch_port}");
    let mut text = std::fs::read_to_string(&cell.config).unwrap();
    text.push_str(&format!(
        "\n[[bridge.access]]\nlisten = \"{watch_endpoint}\"\nmay = \"watch\"\ntls_root_ca = \"watchers/ca.pem\"\n"
    ));
    std::fs::write(&cell.config, text).unwrap();
    (watchers, watch_endpoint)
}

/// Retries `status` for up to 20 s while the bridge comes up, and checks the
/// client with a certificate gets the cell's status.
fn assert_certified_client_gets_in(cell: &Cell, endpoint: &str, with_cert: &Path) {
    let t0 = std::time::Instant::now();
    let out = loop {
        let out = remote(cell, endpoint, Some(with_cert));
        if out.status.success() || t0.elapsed() > std::time::Duration::from_secs(20) {
            break out;
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    };
    assert!(
        out.status.success(),
        "a client with a certificate was refused: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        cell.log("cell-bridge")
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["domain"], cell.domain.as_str());
}

fn assert_uncertified_clients_are_refused(cell: &Cell, endpoint: &str, port: u16) {
    let dir = &cell.dir;
    // A certificate the cell's CA did not sign: refused (its own CA).
    let stranger_dir = dir.join("stranger");
    std::fs::create_dir_all(&stranger_dir).unwrap();
    certificates(&stranger_dir, &["stranger"]);
    let stranger = client_config(dir, Some(&stranger_dir.join("stranger")));
    let out = remote(cell, endpoint, Some(&stranger));
    assert_eq!(
        out.status.code(),
        Some(3),
        "a foreign certificate got in: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    // No certificate at all, and plain TCP to the TLS port: refused.
    let no_cert = client_config(dir, None);
    let out = remote(cell, endpoint, Some(&no_cert));
    assert_eq!(
        out.status.code(),
        Some(3),
        "a client without a certificate got in"
    );
    let out = remote(cell, &format!("tcp/127.0.0.1:{port}"), None);
    assert_eq!(out.status.code(), Some(3), "plain TCP got in");
}

/// The watchers' CA: status on its own endpoint, a named refusal for disable,
/// and nothing at all on the main endpoint.
fn assert_watchers_only_watch_on_their_endpoint(cell: &Cell, watcher: &Path, watch_endpoint: &str) {
    let out = remote(cell, watch_endpoint, Some(watcher));
    assert!(
        out.status.success(),
        "a watcher's certificate was refused on its endpoint: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        cell.log("cell-bridge")
    );
    let out = remote_cmd(cell, watch_endpoint, Some(watcher), &["disable"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a watcher disabled the drives");
    assert!(
        err.contains("bridge.access[0]")
            && err.contains("may = \"watch\"")
            && err.contains("disable"),
        "{err}"
    );
    let s = cell.status();
    assert!(s.hal.drives_enabled, "{s}");
}

/// Neither CA's clients get onto the other's endpoint, and the main one can
/// still stop the drives.
fn assert_endpoints_keep_to_their_own_ca(
    cell: &Cell,
    endpoint: &str,
    watch_endpoint: &str,
    watcher: &Path,
    with_cert: &Path,
) {
    let out = remote(cell, endpoint, Some(watcher));
    assert_eq!(
        out.status.code(),
        Some(3),
        "a watcher got onto the main endpoint"
    );
    let out = remote(cell, watch_endpoint, Some(with_cert));
    assert_eq!(
        out.status.code(),
        Some(3),
        "the main CA's client got onto the watchers' endpoint"
    );
    let out = remote_cmd(cell, endpoint, Some(with_cert), &["disable"]);
    assert!(
        out.status.success(),
        "the main endpoint's client could not stop: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_tls_bridge_lets_in_only_clients_with_a_certificate() {
    let port = free_port();
    let mut cell = Cell::start_with(
        "brtls",
        Options {
            config_edits: tls_edits(port),
            ..Options::default()
        },
    );
    certificates(&cell.dir, &["bridge", "client"]);
    let (watchers, watch_endpoint) = add_watchers_endpoint(&cell);
    let with_cert = client_config(&cell.dir, Some(&cell.dir.join("client")));
    let endpoint = format!("tls/localhost:{port}");
    cell.spawn("cell-bridge", &[]);
    assert_certified_client_gets_in(&cell, &endpoint, &with_cert);
    assert_uncertified_clients_are_refused(&cell, &endpoint, port);
    let watcher = client_config(&cell.dir, Some(&watchers.join("watcher")));
    assert_watchers_only_watch_on_their_endpoint(&cell, &watcher, &watch_endpoint);
    assert_endpoints_keep_to_their_own_ca(&cell, &endpoint, &watch_endpoint, &watcher, &with_cert);
}
