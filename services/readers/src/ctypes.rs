//! The "cell-ctypes" schema: how a recording describes its raw payload bytes.
//!
//! Each MCAP channel carries the payload bytes exactly as they sat in shared
//! memory (`#[repr(C)]`, little endian on every machine the cell runs on). No
//! well-known MCAP encoding describes a C struct, and `jsonschema` would claim the
//! messages are JSON text, so the logger uses its own encoding name and puts a
//! self-describing JSON document into the Schema record (and the same document
//! into the channel's metadata under `schema`):
//!
//! `{"type_name", "size", "alignment", "fields": [{"name", "type", "offset", "count"}]}`
//!
//! That is the contract's generated field table (`cell_shared::schema`), already
//! flattened to primitives, so a reader in any language decodes a message with
//! `struct.unpack_from` or a `numpy` dtype and no code of this project.

use anyhow::{bail, Context, Result};
use cell_shared::channels::ChannelInfo;
use serde::{Deserialize, Serialize};

/// Schema and message encoding name of every channel the logger writes.
pub const ENCODING: &str = "cell-ctypes";

/// One primitive field, as in `cell_shared::schema::Field`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FieldDesc {
    pub name: String,
    #[serde(rename = "type")]
    pub ty: String,
    pub offset: usize,
    pub count: usize,
}

/// The document stored in the Schema record's data.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CtypesSchema {
    pub type_name: String,
    pub size: usize,
    pub alignment: usize,
    pub fields: Vec<FieldDesc>,
}

impl CtypesSchema {
    /// The schema of a contract channel, generated from its payload type.
    pub fn of(info: &ChannelInfo) -> CtypesSchema {
        CtypesSchema {
            type_name: info.type_name.to_string(),
            size: info.size,
            alignment: info.align,
            fields: (info.fields)()
                .into_iter()
                .map(|f| FieldDesc {
                    name: f.name,
                    ty: f.ty.to_string(),
                    offset: f.offset,
                    count: f.count,
                })
                .collect(),
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a schema always serialises")
    }

    /// Parses and checks a schema read back from a file: every field must be a
    /// known primitive and lie inside the payload.
    pub fn parse(data: &[u8]) -> Result<CtypesSchema> {
        let s: CtypesSchema =
            serde_json::from_slice(data).context("schema data is not cell-ctypes JSON")?;
        for f in &s.fields {
            let Some(w) = width(&f.ty) else {
                bail!(
                    "{}: field {} has unknown type {}",
                    s.type_name,
                    f.name,
                    f.ty
                )
            };
            if f.offset + w * f.count > s.size {
                bail!(
                    "{}: field {} lies outside the {}-byte payload",
                    s.type_name,
                    f.name,
                    s.size
                );
            }
        }
        Ok(s)
    }

    pub fn field(&self, name: &str) -> Option<&FieldDesc> {
        self.fields.iter().find(|f| f.name == name)
    }
}

/// Width in bytes of a primitive type name, `None` for an unknown one.
pub fn width(ty: &str) -> Option<usize> {
    Some(match ty {
        "u8" | "i8" | "bool" => 1,
        "u16" | "i16" => 2,
        "u32" | "i32" | "f32" => 4,
        "u64" | "i64" | "f64" => 8,
        _ => return None,
    })
}

/// One decoded primitive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    U(u64),
    I(i64),
    F(f64),
}

impl Value {
    pub fn as_f64(self) -> f64 {
        match self {
            Value::U(v) => v as f64,
            Value::I(v) => v as f64,
            Value::F(v) => v,
        }
    }
    pub fn as_u64(self) -> u64 {
        match self {
            Value::U(v) => v,
            Value::I(v) => v as u64,
            Value::F(v) => v as u64,
        }
    }
}

impl std::fmt::Display for Value {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Value::U(v) => write!(f, "{v}"),
            Value::I(v) => write!(f, "{v}"),
            // Shortest representation that reads back to the same f64.
            Value::F(v) => write!(f, "{v:?}"),
        }
    }
}

/// Element `i` of field `f` in `data` (little endian, as the cell writes it).
/// `None` when the message is too short.
pub fn read(data: &[u8], f: &FieldDesc, i: usize) -> Option<Value> {
    let w = width(&f.ty)?;
    let at = f.offset + i * w;
    let b = data.get(at..at + w)?;
    let mut buf = [0u8; 8];
    buf[..w].copy_from_slice(b);
    let u = u64::from_le_bytes(buf);
    Some(match f.ty.as_str() {
        "u8" | "u16" | "u32" | "u64" | "bool" => Value::U(u),
        "i8" => Value::I(u as u8 as i8 as i64),
        "i16" => Value::I(u as u16 as i16 as i64),
        "i32" => Value::I(u as u32 as i32 as i64),
        "i64" => Value::I(u as i64),
        "f32" => Value::F(f32::from_bits(u as u32) as f64),
        "f64" => Value::F(f64::from_bits(u)),
        _ => return None,
    })
}

/// Reads an unsigned little-endian integer of `width` bytes at `offset`.
pub fn read_uint(data: &[u8], offset: usize, width: usize) -> Option<u64> {
    let b = data.get(offset..offset + width)?;
    let mut buf = [0u8; 8];
    buf[..width].copy_from_slice(b);
    Some(u64::from_le_bytes(buf))
}

/// A payload read out of its bytes; `None` when the length is not its size.
pub fn payload<T: Copy>(data: &[u8]) -> Option<T> {
    (data.len() == std::mem::size_of::<T>())
        // SAFETY: the contract's payloads are plain #[repr(C)] numbers (any bit
        // pattern is a value) and the length matches; read_unaligned copies.
        .then(|| unsafe { std::ptr::read_unaligned(data.as_ptr() as *const T) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use cell_shared::channels::{self, TelemetryBlock, TelemetrySample};
    use core::mem::{offset_of, size_of};

    #[test]
    fn schema_json_round_trips_and_matches_the_layout() {
        let info = channels::TELEMETRY.info();
        let s = CtypesSchema::of(&info);
        let json = s.to_json();
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["type_name"], "cell::TelemetryBlock");
        assert_eq!(v["size"], size_of::<TelemetryBlock>());
        assert_eq!(v["alignment"], 8);
        let f0 = &v["fields"][0];
        assert_eq!(
            (
                f0["name"].as_str(),
                f0["type"].as_str(),
                f0["offset"].as_u64()
            ),
            (Some("tick"), Some("u64"), Some(0))
        );
        let back = CtypesSchema::parse(json.as_bytes()).unwrap();
        assert_eq!(back, s);
        let x = back.field("samples[2].x_m").unwrap();
        assert_eq!(
            x.offset,
            offset_of!(TelemetryBlock, samples)
                + 2 * size_of::<TelemetrySample>()
                + offset_of!(TelemetrySample, x_m)
        );
        assert_eq!((x.ty.as_str(), x.count), ("f64", 3));
    }

    #[test]
    fn every_contract_schema_parses() {
        for c in channels::all() {
            let s = CtypesSchema::of(&c);
            CtypesSchema::parse(s.to_json().as_bytes())
                .unwrap_or_else(|e| panic!("{}: {e:#}", c.name));
        }
    }

    #[test]
    fn bad_schemas_are_refused() {
        let bad_type = r#"{"type_name":"x","size":8,"alignment":8,"fields":[{"name":"a","type":"u128","offset":0,"count":1}]}"#;
        assert!(CtypesSchema::parse(bad_type.as_bytes()).is_err());
        let outside = r#"{"type_name":"x","size":8,"alignment":8,"fields":[{"name":"a","type":"f64","offset":0,"count":2}]}"#;
        assert!(CtypesSchema::parse(outside.as_bytes()).is_err());
    }

    #[test]
    fn values_decode_little_endian() {
        let mut d = vec![0u8; 16];
        d[0..8].copy_from_slice(&(-3i64).to_le_bytes());
        d[8..16].copy_from_slice(&1.25f64.to_le_bytes());
        let i = FieldDesc {
            name: "i".into(),
            ty: "i64".into(),
            offset: 0,
            count: 1,
        };
        let f = FieldDesc {
            name: "f".into(),
            ty: "f64".into(),
            offset: 8,
            count: 1,
        };
        assert_eq!(read(&d, &i, 0), Some(Value::I(-3)));
        assert_eq!(read(&d, &f, 0), Some(Value::F(1.25)));
        assert_eq!(read(&d, &f, 1), None);
        assert_eq!(Value::F(0.1).to_string(), "0.1");
    }
}
