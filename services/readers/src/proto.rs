//! Protobuf messages of the contract's payloads, generated from their field tables.
//!
//! Foxglove, Lichtblick and the `mcap` Python package decode protobuf from the
//! schema alone: the Schema record holds a `FileDescriptorSet`, so every field
//! is plottable with no code of ours. The descriptor and the field order come
//! from the same generated field table as the raw layout (`ctypes`), so the two
//! cannot drift, and a reader turns a message back into the raw payload
//! (`Layout::decode`), which is how `cellctl export`, `report` and `replay` read
//! both kinds of recording.
//!
//! Mapping: each primitive field is one protobuf field, numbered in table order
//! from 1 (fixed-size arrays are packed `repeated`); nested struct fields are
//! flattened with `_` (`total.cycles` -> `total_cycles`); padding (`_pad...`) is
//! left out. A block payload (a `count` field and `samples[i].*`) is either one
//! message per sample (`Shape::PerSample`: telemetry, so each tick has its own
//! `log_time`) or one message with the first `count` samples as a repeated
//! nested message (`Shape::Block`: a reference block, the unit the controller
//! takes). The encoding itself is prost's.

use crate::ctypes::{self, CtypesSchema, FieldDesc, Value};
use anyhow::{anyhow, bail, ensure, Result};
use prost::encoding::{self, DecodeContext, WireType};
use prost::Message as _;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

/// Message encoding (and schema encoding) of a protobuf channel.
pub const ENCODING: &str = "protobuf";
/// Protobuf package of every message the cell writes.
pub const PACKAGE: &str = "cell";
/// Channel metadata key that tells a reader how the channel's messages map to
/// the raw payload (`Shape::key`); absent on raw channels.
pub const SHAPE_KEY: &str = "cell_shape";

/// How a payload's messages are cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// One message per payload.
    Whole,
    /// A block payload as one message with its samples nested.
    Block,
    /// A block payload as one message per sample it holds.
    PerSample,
}

impl Shape {
    pub fn key(self) -> &'static str {
        match self {
            Shape::Whole => "whole",
            Shape::Block => "block",
            Shape::PerSample => "per-sample",
        }
    }

    pub fn from_key(key: &str) -> Option<Shape> {
        [Shape::Whole, Shape::Block, Shape::PerSample]
            .into_iter()
            .find(|s| s.key() == key)
    }
}

/// One primitive field and its protobuf number.
#[derive(Debug, Clone)]
struct Slot {
    tag: u32,
    field: FieldDesc,
    /// The field's type, decided once (the encoder runs per 20 kHz tick).
    prim: Option<Prim>,
}

/// A primitive of the raw layout, as the encoder reads and writes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Prim {
    Unsigned(usize),
    Signed(usize),
    F32,
    F64,
}

impl Prim {
    fn of(ty: &str) -> Option<Prim> {
        Some(match ty {
            "u8" | "bool" => Prim::Unsigned(1),
            "u16" => Prim::Unsigned(2),
            "u32" => Prim::Unsigned(4),
            "u64" => Prim::Unsigned(8),
            "i8" => Prim::Signed(1),
            "i16" => Prim::Signed(2),
            "i32" => Prim::Signed(4),
            "i64" => Prim::Signed(8),
            "f32" => Prim::F32,
            "f64" => Prim::F64,
            _ => return None,
        })
    }

    fn width(self) -> usize {
        match self {
            Prim::Unsigned(w) | Prim::Signed(w) => w,
            Prim::F32 => 4,
            Prim::F64 => 8,
        }
    }

    /// The raw bits of the value at `at`, little-endian, zero-extended; 0
    /// past the payload's end.
    #[inline]
    fn bits(self, data: &[u8], at: usize) -> u64 {
        match self.width() {
            1 => data.get(at).map_or(0, |b| *b as u64),
            2 => copied::<2>(data, at).map_or(0, |b| u16::from_le_bytes(b) as u64),
            4 => copied::<4>(data, at).map_or(0, |b| u32::from_le_bytes(b) as u64),
            _ => copied::<8>(data, at).map_or(0, u64::from_le_bytes),
        }
    }

    /// A varint's value: unsigned as it is, signed sign-extended (as prost
    /// writes int32 and int64).
    #[inline]
    fn varint(self, bits: u64) -> u64 {
        match self {
            Prim::Signed(1) => bits as u8 as i8 as i64 as u64,
            Prim::Signed(2) => bits as u16 as i16 as i64 as u64,
            Prim::Signed(4) => bits as u32 as i32 as i64 as u64,
            _ => bits,
        }
    }
}

/// The samples of a block payload: where they start, their stride, their fields
/// (offsets relative to a sample's start) and the `count` field.
#[derive(Debug, Clone)]
struct Samples {
    base: usize,
    stride: usize,
    max: usize,
    count: FieldDesc,
    slots: Vec<Slot>,
    encoder: Encoder,
    type_name: String,
    /// A sample's own `tick` and `time_ns`, where it has them.
    stamp: Option<(FieldDesc, FieldDesc)>,
}

impl Samples {
    /// Sample `k` of a block payload (shorter, or empty, past its end).
    fn sample<'a>(&self, data: &'a [u8], k: usize) -> &'a [u8] {
        let at = self.base + k * self.stride;
        data.get(at..(at + self.stride).min(data.len()))
            .unwrap_or(&[])
    }
}

/// A payload's protobuf form: its descriptor and the field mapping both ways.
#[derive(Debug, Clone)]
pub struct Layout {
    pub shape: Shape,
    /// Full message name, `cell.TelemetrySample`.
    pub message_name: String,
    /// `FileDescriptorSet` bytes for the Schema record.
    pub descriptor: Vec<u8>,
    raw: CtypesSchema,
    /// Top-level fields (all of them for `Whole`; the block's own for `Block`).
    slots: Vec<Slot>,
    encoder: Encoder,
    samples: Option<Samples>,
    /// The number of the nested samples field (`Block`).
    samples_tag: u32,
}

/// `samples[12].x_m` -> (12, "x_m").
fn sample_field(name: &str) -> Option<(usize, &str)> {
    let rest = name.strip_prefix("samples[")?;
    let (i, field) = rest.split_once("].")?;
    Some((i.parse().ok()?, field))
}

/// A protobuf field name for a flattened field name.
fn proto_name(name: &str) -> String {
    name.replace(['.', '['], "_").replace(']', "")
}

fn proto_type(ty: &str) -> Result<Type> {
    Ok(match ty {
        "f64" => Type::Double,
        "f32" => Type::Float,
        "u64" => Type::Uint64,
        "i64" => Type::Int64,
        "u32" | "u16" | "u8" => Type::Uint32,
        "i32" | "i16" | "i8" => Type::Int32,
        "bool" => Type::Bool,
        _ => bail!("no protobuf type for field type {ty}"),
    })
}

/// The short name of a type: `cell::TelemetryBlock` -> `TelemetryBlock`.
fn short(type_name: &str) -> &str {
    type_name.rsplit("::").next().unwrap_or(type_name)
}

fn descriptor_fields(slots: &[Slot]) -> Result<Vec<FieldDescriptorProto>> {
    slots
        .iter()
        .map(|s| {
            Ok(FieldDescriptorProto {
                name: Some(proto_name(&s.field.name)),
                number: Some(s.tag as i32),
                label: Some(if s.field.count > 1 {
                    Label::Repeated
                } else {
                    Label::Optional
                } as i32),
                r#type: Some(proto_type(&s.field.ty)? as i32),
                ..Default::default()
            })
        })
        .collect()
}

fn numbered(fields: impl Iterator<Item = FieldDesc>) -> Vec<Slot> {
    fields
        .filter(|f| !f.name.starts_with('_'))
        .enumerate()
        .map(|(i, field)| Slot {
            tag: i as u32 + 1,
            prim: Prim::of(&field.ty),
            field,
        })
        .collect()
}

impl Layout {
    /// How the cell writes a contract channel: telemetry one message per tick
    /// (each at its own time), a reference block whole, the rest as they are.
    pub fn for_channel(info: &cell_shared::channels::ChannelInfo) -> Result<Layout> {
        use cell_shared::channels::{REFERENCE, SHADOW_TELEMETRY, TELEMETRY};
        let shape = match info.name {
            n if n == TELEMETRY.name || n == SHADOW_TELEMETRY.name => Shape::PerSample,
            n if n == REFERENCE.name => Shape::Block,
            _ => Shape::Whole,
        };
        Layout::new(&CtypesSchema::of(info), shape)
    }

    /// The protobuf form of a payload described by `raw`. `Block` and
    /// `PerSample` need a block payload.
    pub fn new(raw: &CtypesSchema, shape: Shape) -> Result<Layout> {
        let top = raw
            .fields
            .iter()
            .filter(|f| sample_field(&f.name).is_none())
            .cloned();
        let samples = Self::samples(raw)?;
        if shape != Shape::Whole && samples.is_none() {
            bail!("{} is not a block payload", raw.type_name);
        }
        let name = short(&raw.type_name).to_string();
        let (slots, samples, samples_tag) = match shape {
            Shape::Whole => (numbered(raw.fields.iter().cloned()), None, 0),
            Shape::Block => {
                let slots = numbered(top);
                let tag = slots.len() as u32 + 1;
                (slots, samples, tag)
            }
            Shape::PerSample => (Vec::new(), samples, 0),
        };
        let mut file = FileDescriptorProto {
            name: Some(format!("{PACKAGE}/{name}.proto")),
            package: Some(PACKAGE.into()),
            syntax: Some("proto3".into()),
            ..Default::default()
        };
        let message_name = match (shape, &samples) {
            (Shape::PerSample, Some(s)) => {
                file.message_type.push(DescriptorProto {
                    name: Some(s.type_name.clone()),
                    field: descriptor_fields(&s.slots)?,
                    ..Default::default()
                });
                s.type_name.clone()
            }
            (Shape::Block, Some(s)) => {
                let mut fields = descriptor_fields(&slots)?;
                fields.push(FieldDescriptorProto {
                    name: Some("samples".into()),
                    number: Some(samples_tag as i32),
                    label: Some(Label::Repeated as i32),
                    r#type: Some(Type::Message as i32),
                    type_name: Some(format!(".{PACKAGE}.{name}.{}", s.type_name)),
                    ..Default::default()
                });
                file.message_type.push(DescriptorProto {
                    name: Some(name.clone()),
                    field: fields,
                    nested_type: vec![DescriptorProto {
                        name: Some(s.type_name.clone()),
                        field: descriptor_fields(&s.slots)?,
                        ..Default::default()
                    }],
                    ..Default::default()
                });
                name
            }
            _ => {
                file.message_type.push(DescriptorProto {
                    name: Some(name.clone()),
                    field: descriptor_fields(&slots)?,
                    ..Default::default()
                });
                name
            }
        };
        let descriptor = FileDescriptorSet { file: vec![file] }.encode_to_vec();
        Ok(Layout {
            shape,
            message_name: format!("{PACKAGE}.{message_name}"),
            descriptor,
            raw: raw.clone(),
            encoder: Encoder::new(&slots),
            slots,
            samples,
            samples_tag,
        })
    }

    /// The samples of a block payload, `None` for any other.
    fn samples(raw: &CtypesSchema) -> Result<Option<Samples>> {
        let Some(count) = raw.field("count").cloned() else {
            return Ok(None);
        };
        let first: Vec<&FieldDesc> = raw
            .fields
            .iter()
            .filter(|f| sample_field(&f.name).is_some_and(|(i, _)| i == 0))
            .collect();
        let Some(base) = first.iter().map(|f| f.offset).min() else {
            return Ok(None);
        };
        let max = raw
            .fields
            .iter()
            .filter_map(|f| sample_field(&f.name).map(|(i, _)| i + 1))
            .max()
            .unwrap_or(0);
        let stride = if max > 1 {
            let second = raw
                .fields
                .iter()
                .filter(|f| sample_field(&f.name).is_some_and(|(i, _)| i == 1))
                .map(|f| f.offset)
                .min()
                .ok_or_else(|| anyhow!("{}: samples[1] has no fields", raw.type_name))?;
            second - base
        } else {
            raw.size - base
        };
        let fields: Vec<FieldDesc> = first
            .into_iter()
            .map(|f| FieldDesc {
                name: sample_field(&f.name).expect("filtered").1.to_string(),
                offset: f.offset - base,
                ..f.clone()
            })
            .collect();
        let named = |n: &str| fields.iter().find(|f| f.name == n).cloned();
        let stamp = named("tick").zip(named("time_ns"));
        // TelemetryBlock -> TelemetrySample, ReferenceBlock -> ReferenceSample.
        let stem = short(&raw.type_name);
        let type_name = format!("{}Sample", stem.strip_suffix("Block").unwrap_or(stem));
        let slots = numbered(fields.into_iter());
        Ok(Some(Samples {
            base,
            stride,
            max,
            count,
            encoder: Encoder::new(&slots),
            slots,
            type_name,
            stamp,
        }))
    }

    /// The samples a block holds (`count`, at most the block's room).
    pub fn count(&self, data: &[u8]) -> usize {
        self.samples.as_ref().map_or(1, |s| {
            ctypes::read(data, &s.count, 0).map_or(0, |v| (v.as_u64() as usize).min(s.max))
        })
    }

    /// The `tick` and `time_ns` of sample `k` of a block payload.
    pub fn sample_stamp(&self, data: &[u8], k: usize) -> Option<(u64, u64)> {
        let s = self.samples.as_ref()?;
        let (tick, time) = s.stamp.as_ref()?;
        let at = s.base + k * s.stride;
        let sample = data.get(at..at + s.stride)?;
        Some((
            ctypes::read(sample, tick, 0)?.as_u64(),
            ctypes::read(sample, time, 0)?.as_u64(),
        ))
    }

    /// Appends the message of `data` (the raw payload; for `PerSample` the
    /// block and the sample's index in it) to `out`.
    pub fn encode(&self, data: &[u8], sample: usize, out: &mut Vec<u8>) -> Result<()> {
        ensure!(
            data.len() == self.raw.size,
            "a {} payload has {} bytes, not {}",
            self.raw.type_name,
            data.len(),
            self.raw.size
        );
        match (self.shape, &self.samples) {
            (Shape::PerSample, Some(s)) => s.encoder.encode(s.sample(data, sample), out),
            (Shape::Block, Some(s)) => {
                self.encoder.encode(data, out);
                let mut nested = Vec::with_capacity(s.encoder.room);
                for i in 0..self.count(data) {
                    nested.clear();
                    s.encoder.encode(s.sample(data, i), &mut nested);
                    encoding::bytes::encode(self.samples_tag, &nested, out);
                }
            }
            _ => self.encoder.encode(data, out),
        }
        Ok(())
    }

    /// The raw payload of a message: a block of one sample for `PerSample`
    /// (its `tick` and `time_ns` those of the sample, as the cell's blocks
    /// carry their first sample's).
    pub fn decode(&self, mut msg: &[u8]) -> Result<Vec<u8>> {
        let mut raw = vec![0u8; self.raw.size];
        match (self.shape, &self.samples) {
            (Shape::PerSample, Some(s)) => {
                decode_slots(&s.slots, &mut msg, &mut raw[s.base..s.base + s.stride])?;
                write(&mut raw, &s.count, 0, Value::U(1));
                for inner in s.stamp.iter().flat_map(|(t, n)| [t, n]) {
                    if let Some(top) = self.raw.field(&inner.name) {
                        let v = ctypes::read(&raw[s.base..], inner, 0)
                            .ok_or_else(|| anyhow!("sample field {} out of range", inner.name))?;
                        write(&mut raw, top, 0, v);
                    }
                }
            }
            (Shape::Block, Some(s)) => {
                let mut n = 0;
                while !msg.is_empty() {
                    let (tag, wire) = encoding::decode_key(&mut msg)?;
                    if tag == self.samples_tag {
                        ensure!(n < s.max, "more than {} samples in a block", s.max);
                        let len = encoding::decode_varint(&mut msg)? as usize;
                        ensure!(len <= msg.len(), "a sample runs past the message");
                        let (mut inner, rest) = msg.split_at(len);
                        let at = s.base + n * s.stride;
                        decode_slots(&s.slots, &mut inner, &mut raw[at..at + s.stride])?;
                        msg = rest;
                        n += 1;
                    } else {
                        decode_one(&self.slots, tag, wire, &mut msg, &mut raw)?;
                    }
                }
            }
            _ => decode_slots(&self.slots, &mut msg, &mut raw)?,
        }
        Ok(raw)
    }
}

/// The longest head an [`Op`] writes: a key, and a packed field's byte length.
const HEAD: usize = 10;

/// How a message is written, worked out once from its slots (the logger runs it
/// per tick, up to hundreds of thousands of times a second in lockstep): each
/// field's key, and a packed fixed-width field's length, as ready bytes, then
/// its value. Fields are always written, zeros too, so a reader sees each
/// field in every message; the bytes are prost's (the tests compare them).
#[derive(Debug, Clone, Default)]
struct Encoder {
    ops: Vec<Op>,
    /// The longest message it writes, plus the room of one head.
    room: usize,
}

#[derive(Debug, Clone)]
struct Op {
    head: [u8; HEAD],
    head_len: usize,
    /// The value's offset in the payload (or sample).
    at: usize,
    put: Put,
}

#[derive(Debug, Clone, Copy)]
enum Put {
    /// Little-endian bytes copied as they are: a double, a float, or a packed
    /// array of them.
    Bytes(usize),
    /// One varint.
    Varint(Prim),
    /// A packed array of `count` varints: the length is known only from them.
    Varints(Prim, usize),
    /// A field the descriptor could not name: 0.
    Zero,
}

impl Encoder {
    fn new(slots: &[Slot]) -> Encoder {
        let mut room = HEAD;
        let ops = slots
            .iter()
            .map(|s| {
                let f = &s.field;
                let mut head = Vec::with_capacity(HEAD);
                let put = match s.prim {
                    None => {
                        encoding::encode_key(s.tag, WireType::Varint, &mut head);
                        Put::Zero
                    }
                    Some(p @ (Prim::F64 | Prim::F32)) if f.count > 1 => {
                        let len = p.width() * f.count;
                        encoding::encode_key(s.tag, WireType::LengthDelimited, &mut head);
                        encoding::encode_varint(len as u64, &mut head);
                        Put::Bytes(len)
                    }
                    Some(p) if f.count > 1 => {
                        encoding::encode_key(s.tag, WireType::LengthDelimited, &mut head);
                        Put::Varints(p, f.count)
                    }
                    Some(p) => {
                        encoding::encode_key(s.tag, wire_type(&f.ty), &mut head);
                        match p {
                            Prim::F64 | Prim::F32 => Put::Bytes(p.width()),
                            _ => Put::Varint(p),
                        }
                    }
                };
                room += head.len()
                    + match put {
                        Put::Bytes(n) => n,
                        Put::Varint(_) => 10,
                        Put::Varints(_, count) => 5 + 10 * count,
                        Put::Zero => 1,
                    };
                let mut bytes = [0u8; HEAD];
                bytes[..head.len()].copy_from_slice(&head);
                Op {
                    head: bytes,
                    head_len: head.len(),
                    at: f.offset,
                    put,
                }
            })
            .collect();
        Encoder { ops, room }
    }

    /// Appends the message of `data` to `out`; a value past `data`'s end is 0.
    fn encode(&self, data: &[u8], out: &mut Vec<u8>) {
        let start = out.len();
        out.resize(start + self.room, 0);
        let buf = &mut out[start..];
        let mut p = 0;
        for op in &self.ops {
            // Fixed-width stores: a copy of a known size is a few moves, where
            // one per length would call memcpy for every field.
            buf[p..p + HEAD].copy_from_slice(&op.head);
            p += op.head_len;
            let dst = &mut buf[p..];
            p += match op.put {
                Put::Bytes(8) => copy::<8>(data, op.at, dst),
                Put::Bytes(4) => copy::<4>(data, op.at, dst),
                Put::Bytes(n) => {
                    match data.get(op.at..op.at + n) {
                        Some(b) => dst[..n].copy_from_slice(b),
                        None => dst[..n].fill(0),
                    }
                    n
                }
                Put::Varint(prim) => varint(prim.varint(prim.bits(data, op.at)), dst),
                Put::Varints(prim, count) => {
                    let w = prim.width();
                    let value = |i: usize| prim.varint(prim.bits(data, op.at + i * w));
                    let len: usize = (0..count)
                        .map(|i| encoding::encoded_len_varint(value(i)))
                        .sum();
                    let mut n = varint(len as u64, dst);
                    for i in 0..count {
                        n += varint(value(i), &mut dst[n..]);
                    }
                    n
                }
                Put::Zero => {
                    dst[0] = 0;
                    1
                }
            };
        }
        out.truncate(start + p);
    }
}

/// The `N` bytes at `at` of `data`, if it has them.
#[inline]
fn copied<const N: usize>(data: &[u8], at: usize) -> Option<[u8; N]> {
    data.get(at..at + N).and_then(|b| b.try_into().ok())
}

/// Copies the `N` bytes at `at` of `data` (zeros past its end) to `dst`.
#[inline]
fn copy<const N: usize>(data: &[u8], at: usize, dst: &mut [u8]) -> usize {
    dst[..N].copy_from_slice(&copied::<N>(data, at).unwrap_or([0; N]));
    N
}

/// Writes `v` as a varint to `dst` (prost's encoder), returning its length.
#[inline]
fn varint(v: u64, mut dst: &mut [u8]) -> usize {
    encoding::encode_varint(v, &mut dst);
    encoding::encoded_len_varint(v)
}

fn wire_type(ty: &str) -> WireType {
    match ty {
        "f64" => WireType::SixtyFourBit,
        "f32" => WireType::ThirtyTwoBit,
        _ => WireType::Varint,
    }
}

fn decode_slots(slots: &[Slot], msg: &mut &[u8], raw: &mut [u8]) -> Result<()> {
    while !msg.is_empty() {
        let (tag, wire) = encoding::decode_key(msg)?;
        decode_one(slots, tag, wire, msg, raw)?;
    }
    Ok(())
}

/// Reads the field `tag` into `raw`; an unknown field is skipped.
fn decode_one(
    slots: &[Slot],
    tag: u32,
    wire: WireType,
    msg: &mut &[u8],
    raw: &mut [u8],
) -> Result<()> {
    let Some(s) = slots.iter().find(|s| s.tag == tag) else {
        encoding::skip_field(wire, tag, msg, DecodeContext::default())?;
        return Ok(());
    };
    let f = &s.field;
    let mut values = Vec::with_capacity(f.count);
    if wire == WireType::LengthDelimited {
        let len = encoding::decode_varint(msg)? as usize;
        ensure!(len <= msg.len(), "field {} runs past the message", f.name);
        let (mut body, rest) = msg.split_at(len);
        while !body.is_empty() {
            values.push(take(&f.ty, &mut body)?);
        }
        *msg = rest;
    } else {
        ensure!(
            wire == wire_type(&f.ty),
            "field {} has wire type {wire:?}",
            f.name
        );
        values.push(take(&f.ty, msg)?);
    }
    ensure!(
        values.len() <= f.count,
        "field {} has {} values, room for {}",
        f.name,
        values.len(),
        f.count
    );
    for (i, v) in values.into_iter().enumerate() {
        write(raw, f, i, v);
    }
    Ok(())
}

fn take(ty: &str, buf: &mut &[u8]) -> Result<Value> {
    let fixed = |buf: &mut &[u8], n: usize| -> Result<u64> {
        ensure!(buf.len() >= n, "a value runs past the message");
        let mut b = [0u8; 8];
        b[..n].copy_from_slice(&buf[..n]);
        *buf = &buf[n..];
        Ok(u64::from_le_bytes(b))
    };
    Ok(match ty {
        "f64" => Value::F(f64::from_bits(fixed(buf, 8)?)),
        "f32" => Value::F(f32::from_bits(fixed(buf, 4)? as u32) as f64),
        "i64" | "i32" | "i16" | "i8" => Value::I(encoding::decode_varint(buf)? as i64),
        _ => Value::U(encoding::decode_varint(buf)?),
    })
}

/// Writes element `i` of `f` into `raw` (little endian, truncated to width).
fn write(raw: &mut [u8], f: &FieldDesc, i: usize, v: Value) {
    let Some(w) = ctypes::width(&f.ty) else {
        return;
    };
    let at = f.offset + i * w;
    let Some(dst) = raw.get_mut(at..at + w) else {
        return;
    };
    let bits = match (f.ty.as_str(), v) {
        ("f64", v) => v.as_f64().to_bits(),
        ("f32", v) => (v.as_f64() as f32).to_bits() as u64,
        (_, Value::I(x)) => x as u64,
        (_, v) => v.as_u64(),
    };
    dst.copy_from_slice(&bits.to_le_bytes()[..w]);
}

#[cfg(test)]
mod tests {
    use super::*;
    use cell_shared::channels::{self, ReferenceBlock, TelemetryBlock};

    fn bytes<T>(v: &T) -> &[u8] {
        // SAFETY: test payloads are plain #[repr(C)] data, fully initialised.
        unsafe { std::slice::from_raw_parts(v as *const T as *const u8, std::mem::size_of::<T>()) }
    }

    #[test]
    fn a_telemetry_sample_goes_there_and_back_bit_for_bit() {
        let raw = CtypesSchema::of(&channels::TELEMETRY.info());
        let layout = Layout::new(&raw, Shape::PerSample).unwrap();
        assert_eq!(layout.message_name, "cell.TelemetrySample");
        let mut b = TelemetryBlock {
            count: 2,
            ..Default::default()
        };
        b.samples[1].tick = 1234;
        b.samples[1].time_ns = 61_700_000;
        b.samples[1].q_rad = [0.1, -0.2, f64::MIN_POSITIVE];
        b.samples[1].iq_a = [-1.5, 2.0, -0.0];
        b.samples[1].flags = 7;
        let mut msg = Vec::new();
        layout.encode(bytes(&b), 1, &mut msg).unwrap();
        let back = layout.decode(&msg).unwrap();
        // SAFETY: `decode` returns exactly size_of::<TelemetryBlock>() bytes.
        let d: TelemetryBlock = unsafe { std::ptr::read_unaligned(back.as_ptr() as *const _) };
        assert_eq!(d.count, 1);
        assert_eq!((d.tick, d.time_ns), (1234, 61_700_000));
        assert_eq!(bytes(&d.samples[0]), bytes(&b.samples[1]));
    }

    /// What prost writes for `slots` of `data`, field by field.
    fn prost_encoded(slots: &[Slot], data: &[u8]) -> Vec<u8> {
        use prost::encoding::{double, float, int32, int64, uint32, uint64};
        let mut theirs = Vec::new();
        for s in slots {
            let f = &s.field;
            let Some(prim) = s.prim else {
                uint64::encode(s.tag, &0, &mut theirs);
                continue;
            };
            let vals: Vec<u64> = (0..f.count)
                .map(|i| prim.bits(data, f.offset + i * prim.width()))
                .collect();
            let packed = f.count > 1;
            let t = &mut theirs;
            match prim {
                Prim::F64 => {
                    let v: Vec<f64> = vals.iter().map(|b| f64::from_bits(*b)).collect();
                    if packed {
                        double::encode_packed(s.tag, &v, t)
                    } else {
                        double::encode(s.tag, &v[0], t)
                    }
                }
                Prim::F32 => {
                    let v: Vec<f32> = vals.iter().map(|b| f32::from_bits(*b as u32)).collect();
                    if packed {
                        float::encode_packed(s.tag, &v, t)
                    } else {
                        float::encode(s.tag, &v[0], t)
                    }
                }
                Prim::Signed(w) if w <= 4 => {
                    let v: Vec<i32> = vals.iter().map(|b| prim.varint(*b) as i64 as i32).collect();
                    if packed {
                        int32::encode_packed(s.tag, &v, t)
                    } else {
                        int32::encode(s.tag, &v[0], t)
                    }
                }
                Prim::Signed(_) => {
                    let v: Vec<i64> = vals.iter().map(|b| *b as i64).collect();
                    if packed {
                        int64::encode_packed(s.tag, &v, t)
                    } else {
                        int64::encode(s.tag, &v[0], t)
                    }
                }
                Prim::Unsigned(w) if w <= 4 => {
                    let v: Vec<u32> = vals.iter().map(|b| *b as u32).collect();
                    if packed {
                        uint32::encode_packed(s.tag, &v, t)
                    } else {
                        uint32::encode(s.tag, &v[0], t)
                    }
                }
                Prim::Unsigned(_) => {
                    if packed {
                        uint64::encode_packed(s.tag, &vals, t)
                    } else {
                        uint64::encode(s.tag, &vals[0], t)
                    }
                }
            }
        }
        theirs
    }

    /// Bytes that make every float and integer a different value.
    fn patterned(size: usize) -> Vec<u8> {
        (0..size).map(|i| (i * 37 + 11) as u8).collect()
    }

    /// The encoder, driven by the field tables, writes what prost writes,
    /// field by field, for every channel.
    #[test]
    fn every_channel_is_encoded_as_prost_encodes_each_field() {
        for info in channels::all() {
            let layout = Layout::new(&CtypesSchema::of(&info), Shape::Whole).unwrap();
            let data = patterned(info.size);
            let mut ours = Vec::new();
            layout.encode(&data, 0, &mut ours).unwrap();
            assert_eq!(ours, prost_encoded(&layout.slots, &data), "{}", info.name);
        }
    }

    /// Telemetry's per-tick messages and a reference block's nested samples
    /// are prost's too.
    #[test]
    fn samples_are_encoded_as_prost_encodes_them() {
        let tel = Layout::for_channel(&channels::TELEMETRY.info()).unwrap();
        let data = patterned(channels::TELEMETRY.info().size);
        let s = tel.samples.as_ref().unwrap();
        for k in [0, 7, s.max - 1] {
            let mut ours = vec![0xAA];
            tel.encode(&data, k, &mut ours).unwrap();
            let at = s.base + k * s.stride;
            let theirs = prost_encoded(&s.slots, &data[at..at + s.stride]);
            assert_eq!(ours[0], 0xAA, "appends");
            assert_eq!(&ours[1..], &theirs[..], "sample {k}");
        }
        let refs = Layout::for_channel(&channels::REFERENCE.info()).unwrap();
        let mut data = patterned(channels::REFERENCE.info().size);
        let count = refs.raw.field("count").unwrap().clone();
        write(&mut data, &count, 0, Value::U(3));
        let mut ours = Vec::new();
        refs.encode(&data, 0, &mut ours).unwrap();
        let s = refs.samples.as_ref().unwrap();
        let mut theirs = prost_encoded(&refs.slots, &data);
        for i in 0..3 {
            let at = s.base + i * s.stride;
            let nested = prost_encoded(&s.slots, &data[at..at + s.stride]);
            encoding::bytes::encode(refs.samples_tag, &nested, &mut theirs);
        }
        assert_eq!(ours, theirs);
    }

    #[test]
    fn a_reference_block_keeps_its_samples_and_only_those_counted() {
        let raw = CtypesSchema::of(&channels::REFERENCE.info());
        let layout = Layout::new(&raw, Shape::Block).unwrap();
        let mut b = ReferenceBlock {
            job_id: 9,
            count: 3,
            tick: 64,
            ..Default::default()
        };
        for i in 0..5 {
            b.samples[i].index = 64 + i as u64;
            b.samples[i].x_m = [i as f64, -1.0, 0.25];
        }
        let mut msg = Vec::new();
        layout.encode(bytes(&b), 0, &mut msg).unwrap();
        let back = layout.decode(&msg).unwrap();
        // SAFETY: as above.
        let d: ReferenceBlock = unsafe { std::ptr::read_unaligned(back.as_ptr() as *const _) };
        assert_eq!((d.job_id, d.count, d.tick), (9, 3, 64));
        for i in 0..3 {
            assert_eq!(bytes(&d.samples[i]), bytes(&b.samples[i]));
        }
        assert_eq!(d.samples[3].index, 0, "samples beyond count are not sent");
    }

    #[test]
    fn every_channel_has_a_descriptor_prost_reads_back() {
        for info in channels::all() {
            let raw = CtypesSchema::of(&info);
            let layout = Layout::new(&raw, Shape::Whole).unwrap();
            let set = FileDescriptorSet::decode(layout.descriptor.as_slice()).unwrap();
            let m = &set.file[0].message_type[0];
            let names: Vec<_> = m.field.iter().map(|f| f.name().to_string()).collect();
            assert!(names.iter().all(|n| !n.contains('.')), "{names:?}");
            let unique: std::collections::BTreeSet<_> = names.iter().collect();
            assert_eq!(unique.len(), names.len(), "{} {names:?}", info.name);
            let zero = vec![0u8; info.size];
            let mut msg = Vec::new();
            layout.encode(&zero, 0, &mut msg).unwrap();
            assert_eq!(layout.decode(&msg).unwrap(), zero, "{}", info.name);
        }
    }

    #[test]
    fn a_signed_field_survives_the_varint() {
        let raw = CtypesSchema::of(&channels::FEEDBACK.info());
        let layout = Layout::new(&raw, Shape::Whole).unwrap();
        let fb = channels::HalFeedback {
            counts: [-5, i64::MIN, i64::MAX],
            ..Default::default()
        };
        let mut msg = Vec::new();
        layout.encode(bytes(&fb), 0, &mut msg).unwrap();
        assert_eq!(layout.decode(&msg).unwrap(), bytes(&fb));
    }

    #[test]
    fn a_broken_message_is_an_error_not_a_panic() {
        let raw = CtypesSchema::of(&channels::TELEMETRY.info());
        let layout = Layout::new(&raw, Shape::PerSample).unwrap();
        for bad in [&[0xffu8][..], &[0x0a, 0x50, 1, 2], &[0x09, 1, 2, 3]] {
            assert!(layout.decode(bad).is_err(), "{bad:?}");
        }
    }
}
