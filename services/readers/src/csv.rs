//! CSV export: one file per channel, columns from the recording's own schema.
//!
//! Arrays become `name[0]`, `name[1]`, ...; padding fields (`_pad`) are left
//! out. A block payload (a `count` field and `samples[i].*` fields: telemetry,
//! reference) becomes one row per valid sample, with the block's own fields
//! repeated as `block.*` columns, which is the table pandas and spreadsheets want.
//! Every row starts with the message's `log_time_ns`.

use crate::ctypes::{self, CtypesSchema, FieldDesc};
use crate::read::{for_each_message, load, Schemas};
use anyhow::{Context, Result};
use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

type Cols = Vec<(FieldDesc, usize)>;

/// How the payload of one schema maps to rows and columns.
#[derive(Debug, Clone)]
pub struct Plan {
    header: Vec<String>,
    /// Fields of the payload (flat) or of the block around the samples.
    outer: Cols,
    /// Block payloads: the columns of each sample, and the `count` field.
    samples: Option<(Vec<Cols>, FieldDesc)>,
}

fn is_padding(name: &str) -> bool {
    name.rsplit('.')
        .next()
        .is_some_and(|last| last.starts_with('_'))
}

fn expand(fields: &[&FieldDesc], prefix: &str, strip: &str, header: &mut Vec<String>) -> Cols {
    let mut cols = Vec::new();
    for f in fields.iter().filter(|f| !is_padding(&f.name)) {
        let name = f.name.strip_prefix(strip).unwrap_or(&f.name);
        for i in 0..f.count {
            header.push(if f.count == 1 {
                format!("{prefix}{name}")
            } else {
                format!("{prefix}{name}[{i}]")
            });
            cols.push(((*f).clone(), i));
        }
    }
    cols
}

/// `samples[12].x_m` -> (12, "x_m").
fn sample_index(name: &str) -> Option<(usize, &str)> {
    let rest = name.strip_prefix("samples[")?;
    let (i, tail) = rest.split_once("].")?;
    Some((i.parse().ok()?, tail))
}

impl Plan {
    pub fn new(s: &CtypesSchema) -> Plan {
        let mut header = vec!["log_time_ns".to_string()];
        let count = s.field("count").cloned();
        let n_samples = s
            .fields
            .iter()
            .filter_map(|f| sample_index(&f.name))
            .map(|(i, _)| i + 1)
            .max();
        match (count, n_samples) {
            (Some(count), Some(n)) => {
                let outer: Vec<&FieldDesc> = s
                    .fields
                    .iter()
                    .filter(|f| sample_index(&f.name).is_none())
                    .collect();
                let outer = expand(&outer, "block.", "", &mut header);
                let mut per = Vec::with_capacity(n);
                for k in 0..n {
                    let prefix = format!("samples[{k}].");
                    let fs: Vec<&FieldDesc> = s
                        .fields
                        .iter()
                        .filter(|f| f.name.starts_with(&prefix))
                        .collect();
                    // Only the first sample's columns go into the header; the others
                    // have the same names in the same order.
                    let mut h = Vec::new();
                    per.push(expand(&fs, "", &prefix, &mut h));
                    if k == 0 {
                        header.extend(h);
                    }
                }
                Plan {
                    header,
                    outer,
                    samples: Some((per, count)),
                }
            }
            _ => {
                let all: Vec<&FieldDesc> = s.fields.iter().collect();
                let outer = expand(&all, "", "", &mut header);
                Plan {
                    header,
                    outer,
                    samples: None,
                }
            }
        }
    }

    pub fn header(&self) -> &[String] {
        &self.header
    }

    /// The rows of one message.
    pub fn rows(&self, log_time_ns: u64, data: &[u8]) -> Vec<Vec<String>> {
        let cell = |(f, i): &(FieldDesc, usize)| {
            ctypes::read(data, f, *i).map_or(String::new(), |v| v.to_string())
        };
        let mut first = vec![log_time_ns.to_string()];
        first.extend(self.outer.iter().map(cell));
        match &self.samples {
            None => vec![first],
            Some((per, count)) => {
                let n = ctypes::read(data, count, 0)
                    .map_or(0, |v| v.as_u64() as usize)
                    .min(per.len());
                (0..n)
                    .map(|k| {
                        let mut row = first.clone();
                        row.extend(per[k].iter().map(cell));
                        row
                    })
                    .collect()
            }
        }
    }
}

fn file_name(topic: &str) -> String {
    let s: String = topic
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("{}.csv", s.trim_matches('_'))
}

/// Writes one CSV per channel of `file` into `dir`; returns the files written.
pub fn export_csv(file: &Path, dir: &Path) -> Result<Vec<PathBuf>> {
    let buf = load(file)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut schemas = Schemas::default();
    let mut outs: HashMap<u16, (Plan, BufWriter<File>, PathBuf)> = HashMap::new();
    let mut order: Vec<u16> = Vec::new();
    let info = for_each_message(&buf, |m| {
        let Some(schema) = schemas.of(m)? else {
            return Ok(());
        };
        let (plan, w, path) = match outs.entry(m.channel.id) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(v) => {
                let path = dir.join(file_name(&m.channel.topic));
                let mut w = BufWriter::new(
                    File::create(&path).with_context(|| format!("creating {}", path.display()))?,
                );
                let plan = Plan::new(schema);
                writeln!(w, "{}", plan.header().join(","))?;
                order.push(m.channel.id);
                v.insert((plan, w, path))
            }
        };
        for row in plan.rows(m.log_time, &m.data) {
            writeln!(w, "{}", row.join(","))
                .with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(())
    })?;
    // Channels without a message still get a file (the header), when the
    // summary lists them.
    if let Ok(Some(summary)) = mcap::Summary::read(&buf) {
        let mut ids: Vec<&u16> = summary
            .channels
            .keys()
            .filter(|id| !outs.contains_key(id))
            .collect();
        ids.sort();
        for id in ids {
            let c = &summary.channels[id];
            let Some(schema) = c.schema.as_ref().filter(|s| s.encoding == ctypes::ENCODING) else {
                continue;
            };
            let plan = Plan::new(
                &CtypesSchema::parse(&schema.data)
                    .with_context(|| format!("schema of {}", c.topic))?,
            );
            let path = dir.join(file_name(&c.topic));
            let mut w = BufWriter::new(
                File::create(&path).with_context(|| format!("creating {}", path.display()))?,
            );
            writeln!(w, "{}", plan.header().join(","))?;
            outs.insert(*id, (plan, w, path));
            order.push(*id);
        }
    }
    let mut written = Vec::new();
    for id in order {
        let (_, mut w, path) = outs.remove(&id).expect("every id in order has a writer");
        w.flush()
            .with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    if let Some(t) = info.truncated {
        eprintln!(
            "cell-logger: {} is cut short ({t}); exported up to the last complete chunk",
            file.display()
        );
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cell_shared::channels::{self, HalStatus, TelemetryBlock};

    fn bytes<T: Copy>(v: &T) -> Vec<u8> {
        // SAFETY: the contract's payloads are plain #[repr(C)] data with explicit padding.
        unsafe {
            core::slice::from_raw_parts(v as *const T as *const u8, core::mem::size_of::<T>())
        }
        .to_vec()
    }

    #[test]
    fn flat_payloads_expand_arrays_and_drop_padding() {
        let plan = Plan::new(&CtypesSchema::of(&channels::HAL_STATUS.info()));
        let h = plan.header();
        assert_eq!(&h[..4], ["log_time_ns", "tick", "time_ns", "wall_ns"]);
        assert!(h.contains(&"current_a[2]".to_string()) && h.contains(&"total.cycles".to_string()));
        assert!(!h.iter().any(|c| c.contains("_pad")), "{h:?}");
        let s = HalStatus {
            tick: 7,
            current_a: [0.5, -1.0, 2.25],
            ..Default::default()
        };
        let rows = plan.rows(99, &bytes(&s));
        assert_eq!(rows.len(), 1);
        let col = |name: &str| rows[0][h.iter().position(|c| c == name).unwrap()].clone();
        assert_eq!(
            (col("log_time_ns"), col("tick"), col("current_a[1]")),
            ("99".into(), "7".into(), "-1.0".into())
        );
    }

    #[test]
    fn telemetry_blocks_become_one_row_per_sample() {
        let plan = Plan::new(&CtypesSchema::of(&channels::TELEMETRY.info()));
        let h = plan.header().to_vec();
        assert_eq!(
            &h[..5],
            [
                "log_time_ns",
                "block.tick",
                "block.time_ns",
                "block.count",
                "block.lost"
            ]
        );
        assert_eq!(h[5], "tick");
        assert!(h.contains(&"x_m[2]".to_string()) && h.contains(&"contour_error_m".to_string()));
        let mut b = TelemetryBlock {
            tick: 100,
            count: 3,
            ..Default::default()
        };
        for k in 0..3 {
            b.samples[k].tick = 100 + k as u64;
            b.samples[k].x_m = [k as f64, 0.0, -0.25];
        }
        let rows = plan.rows(5, &bytes(&b));
        assert_eq!(rows.len(), 3, "only the valid samples");
        let ti = h.iter().position(|c| c == "tick").unwrap();
        let xi = h.iter().position(|c| c == "x_m[0]").unwrap();
        assert!(rows.iter().all(|r| r.len() == h.len()));
        assert_eq!(
            (
                rows[2][1].as_str(),
                rows[2][ti].as_str(),
                rows[2][xi].as_str()
            ),
            ("100", "102", "2.0")
        );
    }

    #[test]
    fn file_names_are_safe() {
        assert_eq!(
            file_name("cell/controller/telemetry"),
            "cell_controller_telemetry.csv"
        );
    }
}
