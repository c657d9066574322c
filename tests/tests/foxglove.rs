//! Foxglove-native data. A default recording decodes with a stock protobuf
//! decoder (prost-reflect, from the descriptors in the file alone): every
//! channel, the telemetry one message per tick with continuous ticks and the
//! same values as `cellctl export`, and the 3-D scene. `cell-view` serves a
//! live cell over `foxglove.websocket.v1` (the SDK's name for it:
//! `foxglove.sdk.v1`): advertisement, subscription, and
//! messages that decode from the advertised schemas.

use base64::Engine;
use cell_tests::{bin_dir, Cell, Job, Reaped};
use prost_reflect::{DescriptorPool, DynamicMessage, MessageDescriptor, Value};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn stop(mut child: Reaped) {
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    assert!(child.wait().unwrap().success());
}

fn descriptor(name: &str, data: &[u8]) -> MessageDescriptor {
    DescriptorPool::decode(data)
        .unwrap_or_else(|e| panic!("{name}: not a FileDescriptorSet: {e}"))
        .get_message_by_name(name)
        .unwrap_or_else(|| panic!("the descriptor has no message {name}"))
}

fn u64_of(m: &DynamicMessage, field: &str) -> u64 {
    m.get_field_by_name(field)
        .unwrap_or_else(|| panic!("no field {field}"))
        .as_u64()
        .unwrap_or_else(|| panic!("{field} is not a uint64"))
}

fn f64s(m: &DynamicMessage, field: &str) -> Vec<f64> {
    match m.get_field_by_name(field).as_deref() {
        Some(Value::List(v)) => v.iter().map(|x| x.as_f64().unwrap()).collect(),
        Some(Value::F64(x)) => vec![*x],
        other => panic!("{field}: {other:?}"),
    }
}

/// What a recording decodes to, topic by topic.
#[derive(Default)]
struct Decoded {
    per_topic: BTreeMap<String, u64>,
    /// tick -> (q_rad, iq_a, contour_error_m) of the job's ticks.
    ticks: BTreeMap<u64, (Vec<f64>, Vec<f64>, f64)>,
    last_tick: Option<u64>,
    robots: usize,
    path_points: usize,
}

/// The `id` of every entity in a `foxglove.SceneUpdate`.
fn entity_ids(msg: &DynamicMessage) -> Vec<String> {
    let entities = msg.get_field_by_name("entities").unwrap();
    entities
        .as_list()
        .unwrap()
        .iter()
        .map(|e| {
            e.as_message()
                .unwrap()
                .get_field_by_name("id")
                .unwrap()
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect()
}

/// The points of the path scene's `reference` line.
fn reference_points(msg: &DynamicMessage) -> usize {
    let entities = msg.get_field_by_name("entities").unwrap();
    let entity = entities.as_list().unwrap()[0].as_message().unwrap().clone();
    assert_eq!(
        entity.get_field_by_name("id").unwrap().as_str(),
        Some("reference")
    );
    let lines = entity.get_field_by_name("lines").unwrap();
    let line = lines.as_list().unwrap()[0].as_message().unwrap().clone();
    line.get_field_by_name("points")
        .unwrap()
        .as_list()
        .unwrap()
        .len()
}

/// Decodes every message of the recording from its own descriptors alone,
/// checking the encodings and that telemetry ticks are continuous.
fn decode_recording(buf: &[u8], job_id: u64) -> Decoded {
    let mut descriptors: HashMap<u16, MessageDescriptor> = HashMap::new();
    let mut d = Decoded::default();
    for m in mcap::MessageStream::new(buf).unwrap() {
        let m = m.unwrap();
        let ch = &m.channel;
        let schema = ch.schema.as_ref().expect("every channel has a schema");
        assert_eq!(schema.encoding, "protobuf", "{}", ch.topic);
        assert_eq!(ch.message_encoding, "protobuf", "{}", ch.topic);
        let desc = descriptors
            .entry(ch.id)
            .or_insert_with(|| descriptor(&schema.name, &schema.data))
            .clone();
        let msg = DynamicMessage::decode(desc, m.data.as_ref())
            .unwrap_or_else(|e| panic!("{}: {e}", ch.topic));
        *d.per_topic.entry(ch.topic.clone()).or_default() += 1;
        match ch.topic.as_str() {
            "cell/controller/telemetry" => {
                let tick = u64_of(&msg, "tick");
                assert_eq!(m.log_time, u64_of(&msg, "time_ns"), "each tick at its time");
                if let Some(last) = d.last_tick {
                    assert_eq!(tick, last + 1, "ticks are continuous");
                }
                d.last_tick = Some(tick);
                if u64_of(&msg, "job_id") == job_id {
                    let e = f64s(&msg, "contour_error_m")[0];
                    d.ticks
                        .insert(tick, (f64s(&msg, "q_rad"), f64s(&msg, "iq_a"), e));
                }
            }
            "cell/view/scene" => {
                assert_eq!(schema.name, "foxglove.SceneUpdate");
                if entity_ids(&msg).iter().any(|i| i == "robot") {
                    d.robots += 1;
                }
            }
            "cell/view/path" => {
                assert_eq!(schema.name, "foxglove.SceneUpdate");
                d.path_points = d.path_points.max(reference_points(&msg));
            }
            _ => {}
        }
    }
    d
}

/// Every channel is there, with the whole job, its whole path and the scene
/// at its rate.
fn assert_recording_is_complete(d: &Decoded, summary: &Job) {
    let per_topic = &d.per_topic;
    for topic in [
        "cell/controller/telemetry",
        "cell/controller/status",
        "cell/hal/status",
        "cell/supervisor/state",
        "cell/supervisor/reference",
        "cell/view/scene",
        "cell/view/path",
    ] {
        assert!(
            per_topic.get(topic).copied().unwrap_or(0) > 0,
            "{topic}: {per_topic:?}"
        );
    }
    let job_ticks = (summary.duration_s * 20_000.0) as usize;
    assert!(
        d.ticks.len() + 1 >= job_ticks,
        "{} of {job_ticks} ticks",
        d.ticks.len()
    );
    // The job's whole path, a point per 5 ms of its reference.
    let path_points = d.path_points;
    assert!(
        path_points as f64 >= 0.9 * summary.duration_s / 0.005,
        "{path_points} path points"
    );
    // 50 Hz of cell time over the recording.
    let recorded_s = per_topic["cell/controller/telemetry"] as f64 / 20_000.0;
    let robots = d.robots;
    assert!(
        (robots as f64 - recorded_s * 50.0).abs() <= 2.0,
        "{robots} scenes in {recorded_s} s"
    );
}

/// The same ticks through cellctl export (which reads the protobuf back),
/// bit for bit.
fn assert_export_matches(
    cell: &Cell,
    file: &Path,
    ticks: &BTreeMap<u64, (Vec<f64>, Vec<f64>, f64)>,
) {
    let csv = cell.dir.join("csv");
    let out = cell.cellctl(&[
        "export",
        file.to_str().unwrap(),
        "--csv",
        csv.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(csv.join("cell_controller_telemetry.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("no column {name} in {header:?}"))
    };
    let (tick_c, e_c) = (col("tick"), col("contour_error_m"));
    let q_c: Vec<usize> = (0..3).map(|i| col(&format!("q_rad[{i}]"))).collect();
    let iq_c: Vec<usize> = (0..3).map(|i| col(&format!("iq_a[{i}]"))).collect();
    let mut compared = 0;
    for line in lines {
        let v: Vec<&str> = line.split(',').collect();
        let tick: u64 = v[tick_c].parse().unwrap();
        let Some((q, iq, e)) = ticks.get(&tick) else {
            continue;
        };
        let num = |i: usize| v[i].parse::<f64>().unwrap();
        assert_eq!(num(e_c).to_bits(), e.to_bits(), "tick {tick}");
        for i in 0..3 {
            assert_eq!(num(q_c[i]).to_bits(), q[i].to_bits(), "tick {tick}");
            assert_eq!(num(iq_c[i]).to_bits(), iq[i].to_bits(), "tick {tick}");
        }
        compared += 1;
    }
    assert_eq!(compared, ticks.len(), "every job tick is in the export");
}

#[test]
fn a_default_recording_decodes_with_a_stock_protobuf_decoder_and_matches_the_export() {
    let cell = Cell::start("foxrec");
    let file = cell.dir.join("job.mcap");
    let rec = cell.logger(&file, &[]);
    let summary = cell.job(&["run", "--controller", "cc", "--wait", "--json"]);
    std::thread::sleep(Duration::from_millis(50));
    stop(rec);

    let buf = std::fs::read(&file).unwrap();
    let decoded = decode_recording(&buf, summary.job_id);
    assert_recording_is_complete(&decoded, &summary);
    assert_export_matches(&cell, &file, &decoded.ticks);
}

/// A `foxglove.websocket.v1` client, as the app connects.
struct Client {
    ws: tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>,
}

impl Client {
    fn connect(port: u16) -> Client {
        use tungstenite::client::IntoClientRequest;
        let mut req = format!("ws://127.0.0.1:{port}")
            .into_client_request()
            .unwrap();
        req.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            // foxglove.websocket.v1 under the name the SDK's server speaks it
            // (the same protocol, renamed; the app and Lichtblick offer both).
            "foxglove.sdk.v1".parse().unwrap(),
        );
        let t0 = Instant::now();
        loop {
            match tungstenite::connect(req.clone()) {
                Ok((ws, resp)) => {
                    assert_eq!(resp.headers()["sec-websocket-protocol"], "foxglove.sdk.v1");
                    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
                        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
                    }
                    return Client { ws };
                }
                Err(e) => {
                    assert!(t0.elapsed() < Duration::from_secs(20), "connect: {e}");
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        }
    }

    fn next(&mut self) -> tungstenite::Message {
        self.ws.read().expect("a message within 10 s")
    }
}

/// The channels the view is subscribed to, by topic and subscription id.
const SUBSCRIPTIONS: [(&str, u32); 3] = [
    ("cell/controller/telemetry", 1),
    ("cell/view/scene", 2),
    ("cell/view/path", 3),
];

type Advertised = HashMap<String, (u64, MessageDescriptor)>;

/// Starts `cell-view` on port 0 and returns it with the port it took.
fn start_view(cell: &Cell) -> (Reaped, u16) {
    let mut view = Command::new(bin_dir().join("cell-view"))
        .args(["--listen", "127.0.0.1:0", "--rate", "500", "--config"])
        .arg(&cell.config)
        .env("CELL_DOMAIN", &cell.domain)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map(Reaped::new)
        .expect("cell-view starts");
    let rx = cell_tests::stderr_lines(&mut view);
    let port: u16 = loop {
        let line = rx
            .recv_timeout(Duration::from_secs(20))
            .expect("cell-view says where it listens");
        if let Some(rest) = line.split("ws://127.0.0.1:").nth(1) {
            break rest.split_whitespace().next().unwrap().parse().unwrap();
        }
    };
    (view, port)
}

/// serverInfo, then the advertisement of every channel (possibly in pieces):
/// reads until the subscribed topics are all advertised.
fn advertised_channels(c: &mut Client) -> Advertised {
    let mut channels = Advertised::new();
    let t0 = Instant::now();
    while !SUBSCRIPTIONS.iter().all(|(t, _)| channels.contains_key(*t)) {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "{:?}",
            channels.keys()
        );
        if let tungstenite::Message::Text(t) = c.next() {
            let v: serde_json::Value = serde_json::from_str(&t).unwrap();
            if v["op"] == "advertise" {
                for ch in v["channels"].as_array().unwrap() {
                    assert_eq!(ch["encoding"], "protobuf", "{ch}");
                    assert_eq!(ch["schemaEncoding"], "protobuf", "{ch}");
                    let data = base64::engine::general_purpose::STANDARD
                        .decode(ch["schema"].as_str().unwrap())
                        .unwrap();
                    let name = ch["schemaName"].as_str().unwrap();
                    channels.insert(
                        ch["topic"].as_str().unwrap().to_string(),
                        (ch["id"].as_u64().unwrap(), descriptor(name, &data)),
                    );
                }
            }
        }
    }
    channels
}

fn subscribe_message(channels: &Advertised) -> tungstenite::Message {
    let subscribe = serde_json::json!({
        "op": "subscribe",
        "subscriptions": SUBSCRIPTIONS
            .iter()
            .map(|(t, id)| serde_json::json!({"id": id, "channelId": channels[*t].0}))
            .collect::<Vec<_>>(),
    });
    tungstenite::Message::Text(subscribe.to_string().into())
}

/// Reads messageData until 200 telemetry ticks, 5 scenes and a path came,
/// checking each decodes from its advertised schema; returns the ticks.
fn receive_live_data(c: &mut Client, channels: &Advertised) -> Vec<u64> {
    let mut ticks = Vec::new();
    let (mut scenes, mut paths) = (0, 0);
    let t0 = Instant::now();
    while ticks.len() < 200 || scenes < 5 || paths < 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{} ticks, {scenes} scenes, {paths} paths",
            ticks.len()
        );
        let tungstenite::Message::Binary(b) = c.next() else {
            continue;
        };
        // messageData: opcode 1, subscription id, log time, payload.
        if b[0] != 1 {
            continue;
        }
        let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
        let log_time = u64::from_le_bytes(b[5..13].try_into().unwrap());
        let (topic, _) = SUBSCRIPTIONS.iter().find(|(_, id)| *id == sub).unwrap();
        let msg = DynamicMessage::decode(channels[*topic].1.clone(), &b[13..]).unwrap();
        if sub == 1 {
            assert_eq!(log_time, u64_of(&msg, "time_ns"));
            assert_eq!(f64s(&msg, "q_rad").len(), 3);
            ticks.push(u64_of(&msg, "tick"));
        } else if sub == 2 {
            scenes += 1;
        } else {
            paths += 1;
        }
    }
    ticks
}

/// Stops the view and checks from its summary that it lost nothing of the
/// cell and served both clients.
fn assert_view_stops_having_lost_nothing(view: Reaped) {
    // SAFETY: signalling our own child.
    unsafe { libc::kill(view.id() as i32, libc::SIGINT) };
    let out = view.into_inner().wait_with_output().unwrap();
    assert!(out.status.success());
    let served = String::from_utf8_lossy(&out.stdout);
    let line = served
        .lines()
        .find(|l| l.starts_with("cell/controller/telemetry"))
        .unwrap_or_else(|| panic!("{served}"));
    assert!(
        line.contains(" lost=0 "),
        "the view missed none of the cell: {line}"
    );
    assert!(served.contains("clients at most=2"), "{served}");
}

#[test]
fn cell_view_serves_a_live_cell_to_a_foxglove_websocket_client() {
    let cell = Cell::start("foxview");
    // Port 0: the test asks the server which one it took.
    let (view, port) = start_view(&cell);
    let mut c = Client::connect(port);
    let channels = advertised_channels(&mut c);
    c.ws.send(subscribe_message(&channels)).unwrap();
    // A second viewer that subscribes and then never reads: its queue fills
    // and drops, the first one is served all the same.
    let mut stalled = Client::connect(port);
    stalled.ws.send(subscribe_message(&channels)).unwrap();
    // A job, so that the scene has a path and the telemetry moves.
    let job = cell.json(&["run", "--json"]);
    let ticks = receive_live_data(&mut c, &channels);
    // --rate 500: one tick in 40 of the 20 kHz.
    assert!(ticks.iter().all(|t| t % 40 == 0), "{:?}", &ticks[..10]);
    assert!(ticks.windows(2).all(|w| w[1] > w[0]));
    let _ = cell.cellctl(&["job", &job["job_id"].to_string(), "--wait", "--json"]);
    assert_view_stops_having_lost_nothing(view);
    drop(stalled);
}
