//! A language-neutral description of every payload, generated from the types.
//!
//! The `payload!` macro in `channels/payloads.rs` declares each wire struct and, from the
//! same token list, its field table (`offset_of!`), so the schema can never drift
//! from the layout. Nested structs and arrays of structs are flattened into
//! primitive fields (`samples[3].q_rad`), which is what a `ctypes` or MCAP
//! reader without any code of ours needs.

use serde::Serialize;

/// The code tables of the `u32` fields that carry an enum, by type, with
/// the payload fields that carry each: what `cellctl schema --json` gives
/// under `codes`, so a client of another language can name what it reads.
pub fn code_tables() -> Vec<CodeTable> {
    use crate::wire::*;
    let table = |ty, fields: &[&'static str], codes: Vec<(u32, &'static str)>| CodeTable {
        ty,
        fields: fields.to_vec(),
        codes: codes
            .into_iter()
            .map(|(code, name)| Code { code, name })
            .collect(),
    };
    vec![
        table(
            "ClockMode",
            &[
                "HalFeedback.clock",
                "HalStatus.clock",
                "ControllerStatus.clock",
                "HalRequest.clock",
            ],
            ClockMode::codes(),
        ),
        table(
            "Law",
            &[
                "TelemetrySample.law",
                "ControllerStatus.law",
                "ControllerRequest.law",
            ],
            Law::codes(),
        ),
        table(
            "Fault",
            &["HalFeedback.fault", "HalStatus.fault"],
            Fault::codes(),
        ),
        table("Refusal", &["ControllerStatus.refusal"], Refusal::codes()),
        table(
            "Segment",
            &["ReferenceSample.segment", "TelemetrySample.segment"],
            Segment::codes(),
        ),
        table("LoopState", &["ControllerStatus.state"], LoopState::codes()),
        table("CellState", &["SupervisorState.state"], CellState::codes()),
        table(
            "HalRequestKind",
            &["HalRequest.kind"],
            HalRequestKind::codes(),
        ),
        table(
            "ControllerRequestKind",
            &["ControllerRequest.kind"],
            ControllerRequestKind::codes(),
        ),
    ]
}

/// One enum's codes (`code_tables`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct CodeTable {
    #[serde(rename = "type")]
    pub ty: &'static str,
    /// `Payload.field` of every field that carries it.
    pub fields: Vec<&'static str>,
    pub codes: Vec<Code>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Code {
    pub code: u32,
    pub name: &'static str,
}

/// One primitive field of a payload.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Field {
    pub name: String,
    /// One of u8 u16 u32 u64 i8 i16 i32 i64 f32 f64 bool.
    #[serde(rename = "type")]
    pub ty: &'static str,
    /// Byte offset from the start of the payload.
    pub offset: usize,
    /// Number of consecutive elements (1 for a scalar).
    pub count: usize,
}

/// A type that can describe its own fields at a given offset.
pub trait FieldType {
    /// `Some(name)` for primitives; arrays of primitives collapse into one field.
    const PRIMITIVE: Option<&'static str> = None;
    fn describe(name: &str, offset: usize, out: &mut Vec<Field>);
}

macro_rules! primitive {
    ($($t:ty => $n:literal),*) => {$(
        impl FieldType for $t {
            const PRIMITIVE: Option<&'static str> = Some($n);
            fn describe(name: &str, offset: usize, out: &mut Vec<Field>) {
                out.push(Field { name: name.to_string(), ty: $n, offset, count: 1 });
            }
        }
    )*};
}
primitive!(u8 => "u8", u16 => "u16", u32 => "u32", u64 => "u64", i8 => "i8", i16 => "i16",
           i32 => "i32", i64 => "i64", f32 => "f32", f64 => "f64", bool => "bool");

impl<T: FieldType, const N: usize> FieldType for [T; N] {
    fn describe(name: &str, offset: usize, out: &mut Vec<Field>) {
        match T::PRIMITIVE {
            Some(ty) => out.push(Field {
                name: name.to_string(),
                ty,
                offset,
                count: N,
            }),
            None => {
                let stride = core::mem::size_of::<T>();
                for i in 0..N {
                    T::describe(&format!("{name}[{i}]"), offset + i * stride, out);
                }
            }
        }
    }
}

/// A top-level payload: its stable type name and its flattened fields.
pub trait Payload: FieldType + Copy + 'static {
    const TYPE_NAME: &'static str;
    fn fields() -> Vec<Field> {
        let mut out = Vec::new();
        Self::describe("", 0, &mut out);
        out
    }
}

/// Declares a wire payload (the caller must `use iceoryx2::prelude::ZeroCopySend`): `#[repr(C)]`, `ZeroCopySend`, a stable `type_name`,
/// and its schema, all from one declaration.
#[macro_export]
macro_rules! payload {
    (
        $(#[doc = $doc:literal])*
        $name:ident = $tname:literal {
            $( $(#[doc = $fdoc:literal])* $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[doc = $doc])*
        #[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
        #[repr(C)]
        #[type_name($tname)]
        pub struct $name {
            $( $(#[doc = $fdoc])* pub $field: $ty ),*
        }

        impl $crate::schema::FieldType for $name {
            fn describe(name: &str, offset: usize, out: &mut Vec<$crate::schema::Field>) {
                let dot = if name.is_empty() { String::new() } else { format!("{name}.") };
                $(
                    <$ty as $crate::schema::FieldType>::describe(
                        &format!("{dot}{}", stringify!($field)),
                        offset + core::mem::offset_of!($name, $field),
                        out,
                    );
                )*
            }
        }

        impl $crate::schema::Payload for $name {
            const TYPE_NAME: &'static str = $tname;
        }

        impl Default for $name {
            fn default() -> Self {
                // SAFETY: every payload is plain old data (integers, floats, arrays of
                // them); the all-zero bit pattern is a valid value of each.
                unsafe { core::mem::zeroed() }
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::channels::*;

    fn fields_of(payload: &str) -> Vec<Field> {
        let mut out = Vec::new();
        let describe: fn(&str, usize, &mut Vec<Field>) = match payload {
            "HalFeedback" => HalFeedback::describe,
            "HalStatus" => HalStatus::describe,
            "HalRequest" => HalRequest::describe,
            "ControllerStatus" => ControllerStatus::describe,
            "ControllerRequest" => ControllerRequest::describe,
            "TelemetrySample" => TelemetrySample::describe,
            "ReferenceSample" => ReferenceSample::describe,
            "SupervisorState" => SupervisorState::describe,
            other => panic!("no payload {other}"),
        };
        describe("", 0, &mut out);
        out
    }

    #[test]
    fn every_code_table_names_real_u32_fields() {
        for t in code_tables() {
            assert!(!t.codes.is_empty(), "{}", t.ty);
            for f in &t.fields {
                let (payload, field) = f.split_once('.').unwrap();
                let found = fields_of(payload).into_iter().find(|x| x.name == field);
                let found = found.unwrap_or_else(|| panic!("{f} is not a field"));
                assert_eq!(found.ty, "u32", "{f}");
            }
        }
    }
}
