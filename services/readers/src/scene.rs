//! The cell in 3-D as Foxglove's well-known `foxglove.SceneUpdate`.
//!
//! Built from the telemetry and reference samples a recorder or viewer sees
//! anyway, at a viewer's rate (`PERIOD_NS` of cell time, not 20 kHz):
//!
//! * `robot`: the base triangle, the three upper arms, the forearm
//!   parallelograms and the platform, from the measured arm angles and platform
//!   position through the configured geometry;
//! * `trail`: the measured platform path of the last `TRAIL_NS`;
//! * `reference`: the current job's path as streamed so far, on a topic of its
//!   own (`PATH_TOPIC`), sent when a job starts, once a second while it grows
//!   and once when it stops growing. A viewer that seeks fills each topic with its last message before
//!   the seek time, so on its own topic the path is there at once; inside the
//!   50 Hz scene it would be missing until its next resend.
//!
//! Everything is in the frame `base` (the base triangle's centre, z up), in
//! metres.

use cell_shared::channels::{ReferenceBlock, TelemetrySample};
use cell_shared::config::Geometry;
use cell_shared::kinematics::Delta;
use foxglove::messages::{
    line_primitive, Color, Duration as FoxDuration, LinePrimitive, Point3, Pose, Quaternion,
    SceneEntity, SceneUpdate, SpherePrimitive, Timestamp, Vector3 as FoxVector3,
};
use nalgebra::Vector3;
use std::collections::VecDeque;

/// Topic of the scene in a recording and on a live view.
pub const TOPIC: &str = "cell/view/scene";
/// Topic of the reference path, also a `foxglove.SceneUpdate`.
pub const PATH_TOPIC: &str = "cell/view/path";
/// Frame of every entity.
pub const FRAME: &str = "base";
/// Cell time between two scene updates: 50 Hz.
pub const PERIOD_NS: u64 = 20_000_000;
/// Measured path kept in the trail.
pub const TRAIL_NS: u64 = 1_000_000_000;
/// Time between two trail points, and two reference path points (0.4 mm at
/// the paper's 8 cm/s): a scene of a few kB, 50 times a second.
const POINT_NS: u64 = 5_000_000;
/// The reference path is sent again this often while it grows (and at once
/// when a job starts).
const PATH_EVERY_NS: u64 = 1_000_000_000;
/// Half the width drawn for a forearm parallelogram [m] (a drawing choice:
/// the geometry has no width).
const HALF_WIDTH_M: f64 = 0.006;

/// The geometry that draws the scene. A config named on the command line must
/// load; without one, a missing default file only leaves the scene out.
/// The cell's config, found as every command of the cell finds it
/// (`cell_shared::locate`); `None`, with a warning, when no place has one.
/// `ask_cell`: the running cell of this domain may be asked for its file.
pub fn config(
    explicit: Option<&std::path::Path>,
    ask_cell: bool,
    who: &str,
) -> anyhow::Result<Option<cell_shared::config::CellConfig>> {
    use anyhow::Context;
    let Some((path, source)) = cell_shared::locate::config_file(explicit, ask_cell) else {
        eprintln!(
            "{who}: warning: no scene: no cell config in any of {} (--config FILE gives the cell's geometry)",
            cell_shared::locate::places()
        );
        return Ok(None);
    };
    let cfg = cell_shared::config::CellConfig::load(&path)
        .with_context(|| format!("{} config", source.text()))?;
    Ok(Some(cfg))
}

pub struct Scene {
    delta: Delta,
    path_job: u64,
    path: Vec<Point3>,
    /// A new job (or none yet): the path goes out at the next update.
    path_changed: bool,
    /// Points in the path when it last went out.
    path_sent: usize,
    /// Points in the path at the last update.
    path_at_update: usize,
    last_path_ns: Option<u64>,
    last_point_ref_ns: Option<u64>,
    trail: VecDeque<(u64, Point3)>,
    last_update_ns: Option<u64>,
}

fn point(v: &Vector3<f64>) -> Point3 {
    Point3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn color(r: f64, g: f64, b: f64) -> Option<Color> {
    Some(Color { r, g, b, a: 1.0 })
}

fn line(
    kind: line_primitive::Type,
    points: Vec<Point3>,
    c: Option<Color>,
    px: f64,
) -> LinePrimitive {
    LinePrimitive {
        r#type: kind as i32,
        pose: Some(identity()),
        thickness: px,
        scale_invariant: true,
        points,
        color: c,
        ..Default::default()
    }
}

fn identity() -> Pose {
    Pose {
        position: Some(FoxVector3::default()),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

fn timestamp(ns: u64) -> Option<Timestamp> {
    Some(Timestamp::new(
        (ns / 1_000_000_000) as u32,
        (ns % 1_000_000_000) as u32,
    ))
}

impl Scene {
    pub fn new(geometry: &Geometry) -> Scene {
        Scene {
            delta: Delta::new(geometry),
            path_job: 0,
            path: Vec::new(),
            path_changed: true,
            path_sent: 0,
            path_at_update: 0,
            last_path_ns: None,
            last_point_ref_ns: None,
            trail: VecDeque::new(),
            last_update_ns: None,
        }
    }

    /// Takes a job's reference block: a new job starts a new path.
    pub fn on_reference(&mut self, b: &ReferenceBlock) {
        if b.job_id != self.path_job {
            self.path_job = b.job_id;
            self.path.clear();
            self.last_point_ref_ns = None;
            self.path_changed = true;
        }
        for s in &b.samples[..(b.count as usize).min(b.samples.len())] {
            if self
                .last_point_ref_ns
                .is_some_and(|t| s.time_ns < t + POINT_NS && s.time_ns >= t)
            {
                continue;
            }
            self.last_point_ref_ns = Some(s.time_ns);
            self.path.push(point(&Vector3::from(s.x_m)));
        }
    }

    /// Takes a telemetry sample; returns the robot and the trail when an update
    /// is due, and with it the reference path when that is due
    /// (`PATH_TOPIC`).
    pub fn on_sample(&mut self, s: &TelemetrySample) -> Option<(SceneUpdate, Option<SceneUpdate>)> {
        let t = s.time_ns;
        // A new epoch (reset) or a clock that went back starts afresh.
        if self.last_update_ns.is_some_and(|last| t < last) {
            self.trail.clear();
            self.last_update_ns = None;
        }
        let x = Vector3::from(s.x_m);
        if self
            .trail
            .back()
            .is_none_or(|(last, _)| t >= last + POINT_NS)
        {
            self.trail.push_back((t, point(&x)));
        }
        while self
            .trail
            .front()
            .is_some_and(|(first, _)| first + TRAIL_NS < t)
        {
            self.trail.pop_front();
        }
        if self.last_update_ns.is_some_and(|last| t < last + PERIOD_NS) {
            return None;
        }
        self.last_update_ns = Some(t);
        let scene = SceneUpdate {
            deletions: Vec::new(),
            entities: vec![self.robot(s), self.trail_entity(t)],
        };
        // Once a second while it grows, and once more when it stops growing,
        // so that the last message holds the whole path.
        let grew = self.path.len() != self.path_at_update;
        self.path_at_update = self.path.len();
        let path_due = self.path.len() != self.path_sent
            && (!grew
                || self
                    .last_path_ns
                    .is_none_or(|last| t < last || t >= last + PATH_EVERY_NS));
        let path = (self.path_changed || path_due).then(|| {
            self.path_changed = false;
            self.last_path_ns = Some(t);
            self.path_sent = self.path.len();
            SceneUpdate {
                deletions: Vec::new(),
                entities: vec![self.path_entity(t)],
            }
        });
        Some((scene, path))
    }

    fn entity(id: &str, t: u64, lines: Vec<LinePrimitive>) -> SceneEntity {
        SceneEntity {
            timestamp: timestamp(t),
            frame_id: FRAME.into(),
            id: id.into(),
            lifetime: Some(FoxDuration::new(0, 0)),
            frame_locked: true,
            lines,
            ..Default::default()
        }
    }

    fn robot(&self, s: &TelemetrySample) -> SceneEntity {
        use line_primitive::Type::{LineList, LineLoop};
        let p = Vector3::from(s.x_m);
        let sk = self.delta.skeleton(&Vector3::from(s.q_rad), &p);
        let base = sk.shoulders.iter().map(point).collect();
        let platform = sk.wrists.iter().map(point).collect();
        let mut arms = Vec::new();
        let mut forearms = Vec::new();
        for i in 0..3 {
            arms.push(point(&sk.shoulders[i]));
            arms.push(point(&sk.elbows[i]));
            // The parallelogram's two rods, apart along the elbow's axis.
            let axis =
                Vector3::new(-sk.shoulders[i].y, sk.shoulders[i].x, 0.0).normalize() * HALF_WIDTH_M;
            for side in [-1.0, 1.0] {
                forearms.push(point(&(sk.elbows[i] + axis * side)));
                forearms.push(point(&(sk.wrists[i] + axis * side)));
            }
        }
        let mut e = Self::entity(
            "robot",
            s.time_ns,
            vec![
                line(LineLoop, base, color(0.55, 0.55, 0.6), 4.0),
                line(LineList, arms, color(0.95, 0.55, 0.1), 6.0),
                line(LineList, forearms, color(0.3, 0.6, 0.95), 3.0),
                line(LineLoop, platform, color(0.2, 0.8, 0.4), 4.0),
            ],
        );
        e.spheres.push(SpherePrimitive {
            pose: Some(Pose {
                position: Some(FoxVector3 {
                    x: p.x,
                    y: p.y,
                    z: p.z,
                }),
                ..identity()
            }),
            size: Some(FoxVector3 {
                x: 0.003,
                y: 0.003,
                z: 0.003,
            }),
            color: color(0.9, 0.1, 0.1),
        });
        e
    }

    fn trail_entity(&self, t: u64) -> SceneEntity {
        let points = self.trail.iter().map(|(_, p)| *p).collect();
        Self::entity(
            "trail",
            t,
            vec![line(
                line_primitive::Type::LineStrip,
                points,
                color(0.9, 0.1, 0.1),
                2.0,
            )],
        )
    }

    fn path_entity(&self, t: u64) -> SceneEntity {
        Self::entity(
            "reference",
            t,
            vec![line(
                line_primitive::Type::LineStrip,
                self.path.clone(),
                color(0.65, 0.2, 0.8),
                2.0,
            )],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cell_shared::config::CellConfig;

    fn config() -> CellConfig {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/cell.toml");
        CellConfig::load(&root).unwrap()
    }

    fn sample(cfg: &CellConfig, t_ns: u64, x: [f64; 3]) -> TelemetrySample {
        let d = Delta::new(&cfg.geometry);
        let q = d.inverse(&Vector3::from(x)).unwrap();
        TelemetrySample {
            time_ns: t_ns,
            x_m: x,
            q_rad: [q.x, q.y, q.z],
            ..Default::default()
        }
    }

    #[test]
    fn updates_come_at_fifty_hertz_of_cell_time_with_the_robot_in_them() {
        let cfg = config();
        let mut scene = Scene::new(&cfg.geometry);
        let mut updates = Vec::new();
        let mut paths = 0;
        for k in 0..20_000u64 {
            let x = [0.005 * (k as f64 * 1e-4).sin(), 0.0, -0.055];
            if let Some((u, path)) = scene.on_sample(&sample(&cfg, k * 50_000, x)) {
                assert_eq!(u.entities.len(), 2, "robot and trail");
                updates.push(u);
                paths += path.is_some() as usize;
            }
        }
        assert_eq!(updates.len(), 50, "one second of 20 kHz at 50 Hz");
        assert_eq!(
            paths, 1,
            "the (empty) path once, at the start: no job streams"
        );
        let robot = &updates[10].entities[0];
        assert_eq!(robot.id, "robot");
        // Base loop, arms, forearm rods, platform loop.
        let n: Vec<usize> = robot.lines.iter().map(|l| l.points.len()).collect();
        assert_eq!(n, vec![3, 6, 12, 3]);
        let trail = &updates[49].entities[1];
        assert_eq!(trail.id, "trail");
        let n = trail.lines[0].points.len();
        assert!((190..=201).contains(&n), "a second at 5 ms: {n}");
    }

    #[test]
    fn a_new_job_replaces_the_reference_path() {
        let cfg = config();
        let mut scene = Scene::new(&cfg.geometry);
        let mut b = ReferenceBlock {
            job_id: 1,
            count: 64,
            ..Default::default()
        };
        for (i, s) in b.samples.iter_mut().enumerate() {
            s.time_ns = i as u64 * 50_000;
            s.x_m = [0.0, 0.0, -0.05];
        }
        scene.on_reference(&b);
        assert_eq!(scene.path.len(), 1, "one point per 5 ms of 3.2 ms");
        b.job_id = 2;
        b.count = 1;
        scene.on_reference(&b);
        assert_eq!(scene.path.len(), 1);
        let (_, path) = scene
            .on_sample(&sample(&cfg, 0, [0.0, 0.0, -0.05]))
            .unwrap();
        let path = path.expect("a new job's path goes out at once");
        assert_eq!(path.entities[0].id, "reference");
        assert_eq!(path.entities[0].lines[0].points.len(), 1);
    }

    /// While a job streams, its path goes out once a second, each time with
    /// what has streamed so far, and once more when it stops growing; then it
    /// is not resent.
    #[test]
    fn a_growing_path_goes_out_once_a_second() {
        let cfg = config();
        let mut scene = Scene::new(&cfg.geometry);
        let mut sent = Vec::new();
        let mut ref_ns = 0u64;
        for k in 0..60_000u64 {
            let t_ns = k * 50_000;
            // 2.5 s of job, 64 samples a block, then the job is done.
            if k % 64 == 0 && t_ns < 2_500_000_000 {
                let mut b = ReferenceBlock {
                    job_id: 7,
                    count: 64,
                    ..Default::default()
                };
                for s in b.samples.iter_mut() {
                    s.time_ns = ref_ns;
                    s.x_m = [1e-3 * (ref_ns as f64 * 1e-9), 0.0, -0.05];
                    ref_ns += 50_000;
                }
                scene.on_reference(&b);
            }
            if let Some((_, Some(path))) = scene.on_sample(&sample(&cfg, t_ns, [0.0, 0.0, -0.05])) {
                sent.push((t_ns, path.entities[0].lines[0].points.len()));
            }
        }
        let times: Vec<u64> = sent.iter().map(|(t, _)| t / 1_000_000).collect();
        // Once a second, and once at the first update after it stopped growing.
        assert_eq!(times, vec![0, 1000, 2000, 2520], "{sent:?}");
        assert!(sent.windows(2).all(|w| w[1].1 > w[0].1), "{sent:?}");
        assert_eq!(sent[3].1, 501, "2.5 s of path at 5 ms: {sent:?}");
    }

    #[test]
    fn the_shipped_layout_plots_fields_the_recording_has() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let text = std::fs::read_to_string(root.join("config/foxglove-layout.json")).unwrap();
        let layout: serde_json::Value = serde_json::from_str(&text).unwrap();
        let raw = crate::ctypes::CtypesSchema::of(&cell_shared::channels::TELEMETRY.info());
        let sample = crate::proto::Layout::new(&raw, crate::proto::Shape::PerSample).unwrap();
        let set = <prost_types::FileDescriptorSet as prost::Message>::decode(
            sample.descriptor.as_slice(),
        )
        .unwrap();
        let fields: Vec<&str> = set.file[0].message_type[0]
            .field
            .iter()
            .map(|f| f.name())
            .collect();
        let mut checked = 0;
        for panel in layout["configById"].as_object().unwrap().values() {
            for p in panel["paths"].as_array().into_iter().flatten() {
                let path = p["value"].as_str().unwrap();
                if let Some(rest) = path.strip_prefix("\"cell/controller/telemetry\".") {
                    let field = rest.split('[').next().unwrap();
                    assert!(
                        fields.contains(&field),
                        "{path}: no field {field} in {fields:?}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked >= 5, "{checked} telemetry paths");
        let topics = &layout["configById"]["3D!cell"]["topics"];
        for topic in [TOPIC, PATH_TOPIC] {
            assert_eq!(
                topics[topic]["visible"], true,
                "the 3-D panel shows {topic}"
            );
        }
        // Lichtblick and Foxglove read a panel's title under their own keys.
        for (id, panel) in layout["configById"].as_object().unwrap() {
            for key in ["lichtblickPanelTitle", "foxglovePanelTitle"] {
                assert!(panel[key].is_string(), "{id} has no {key}");
            }
        }
    }
}
