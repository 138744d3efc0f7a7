//! Messages as JSON, decoded from the FileDescriptorSet in their channel's schema, for `vpd cat`:
//! one object per message with its topic, times, sequence and fields (keys sorted; a field
//! with presence that is unset is left out, proto3 scalars without it are shown with their
//! value). Enums by value name, 64-bit integers as JSON numbers, non-finite floats as strings,
//! `bytes` fields as base64 or elided to their length.

use crate::export::descriptor;
use crate::table::{declared, field_value};
use base64::Engine;
use prost_reflect::{DynamicMessage, Kind, MapKey, MessageDescriptor, ReflectMessage, Value};
use serde_json::{json, Map, Value as Json};
use std::collections::HashMap;

/// How `bytes` fields (and the data of messages that cannot be decoded) are shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BytesMode {
    /// `{"bytes": N}` in place of the data.
    #[default]
    Elide,
    /// The data in standard base64.
    Base64,
}

fn bytes(b: &[u8], mode: BytesMode) -> Json {
    match mode {
        BytesMode::Elide => json!({ "bytes": b.len() }),
        BytesMode::Base64 => Json::String(base64::engine::general_purpose::STANDARD.encode(b)),
    }
}

fn float(v: f64) -> Json {
    serde_json::Number::from_f64(v)
        .map(Json::Number)
        .unwrap_or_else(|| Json::String(v.to_string()))
}

fn key(k: &MapKey) -> String {
    match k {
        MapKey::Bool(b) => b.to_string(),
        MapKey::I32(v) => v.to_string(),
        MapKey::I64(v) => v.to_string(),
        MapKey::U32(v) => v.to_string(),
        MapKey::U64(v) => v.to_string(),
        MapKey::String(s) => s.clone(),
    }
}

fn value(v: &Value, kind: &Kind, mode: BytesMode) -> Json {
    match v {
        Value::Bool(b) => Json::Bool(*b),
        Value::I32(x) => json!(x),
        Value::I64(x) => json!(x),
        Value::U32(x) => json!(x),
        Value::U64(x) => json!(x),
        Value::F32(x) => float(*x as f64),
        Value::F64(x) => float(*x),
        Value::String(s) => Json::String(s.clone()),
        Value::Bytes(b) => bytes(b, mode),
        Value::EnumNumber(n) => match kind {
            Kind::Enum(e) => e
                .get_value(*n)
                .map(|ev| Json::String(ev.name().to_string()))
                .unwrap_or_else(|| json!(n)),
            _ => json!(n),
        },
        Value::Message(m) => message(m, mode),
        Value::List(items) => Json::Array(items.iter().map(|i| value(i, kind, mode)).collect()),
        Value::Map(entries) => {
            let vk = match kind {
                Kind::Message(entry) => entry.map_entry_value_field().kind(),
                k => k.clone(),
            };
            let mut sorted: Vec<_> = entries.iter().collect();
            sorted.sort_by_key(|(k, _)| key(k));
            Json::Object(
                sorted
                    .into_iter()
                    .map(|(k, v)| (key(k), value(v, &vk, mode)))
                    .collect(),
            )
        }
    }
}

/// A decoded message as a JSON object of its fields.
pub fn message(m: &DynamicMessage, mode: BytesMode) -> Json {
    let mut obj = Map::new();
    for f in declared(&m.descriptor()) {
        if let Some(v) = field_value(m, &f) {
            obj.insert(f.name().to_string(), value(&v, &f.kind(), mode));
        }
    }
    Json::Object(obj)
}

/// Decodes the messages of any channel into JSON lines, caching each channel's descriptor.
#[derive(Default)]
pub struct JsonLines {
    descriptors: HashMap<u16, Result<MessageDescriptor, String>>,
    pub mode: BytesMode,
}

impl JsonLines {
    pub fn new(mode: BytesMode) -> Self {
        JsonLines {
            descriptors: HashMap::new(),
            mode,
        }
    }

    /// The JSON object of one message: `topic`, `log_time`, `publish_time`, `sequence`, `schema`
    /// and `message` (the decoded fields), or, when it does not decode, `error` (why) and `data`.
    pub fn line(&mut self, m: &vpd_log::MessageRef<'_>) -> Json {
        let d = self
            .descriptors
            .entry(m.channel.id)
            .or_insert_with(|| descriptor(m.channel));
        let decoded = match d {
            Ok(d) => DynamicMessage::decode(d.clone(), m.data)
                .map(|msg| message(&msg, self.mode))
                .map_err(|e| {
                    format!(
                        "expected a {} message ({} bytes): {e}",
                        d.full_name(),
                        m.data.len()
                    )
                }),
            Err(why) => Err(why.clone()),
        };
        let mut o = json!({
            "topic": m.topic(),
            "log_time": m.log_time,
            "publish_time": m.publish_time,
            "sequence": m.sequence,
            "schema": m.schema_name(),
        });
        match decoded {
            Ok(v) => o["message"] = v,
            Err(why) => {
                o["error"] = Json::String(why);
                o["data"] = bytes(m.data, self.mode);
            }
        }
        o
    }
}

/// Writes the messages of `log` that `sel` selects to `out` as JSON lines (in log-time order for
/// an indexed log, file order for a scanned one). Returns how many were written.
pub fn cat(
    log: &std::path::Path,
    sel: &vpd_log::copy::Selection,
    mode: BytesMode,
    out: &mut dyn std::io::Write,
) -> crate::Result<u64> {
    use std::ops::ControlFlow;
    let r = vpd_log::LogReader::open(log)?;
    let f = vpd_log::copy::resolve(log, &r, sel)?;
    let mut lines = JsonLines::new(mode);
    let mut n = 0u64;
    let flow = r.visit(&f, |m| {
        if !sel.wants(m.topic()) {
            return ControlFlow::Continue(());
        }
        let line = lines.line(&m);
        match serde_json::to_writer(&mut *out, &line)
            .map_err(std::io::Error::from)
            .and_then(|()| out.write_all(b"\n"))
        {
            Ok(()) => {
                n += 1;
                ControlFlow::Continue(())
            }
            Err(e) => ControlFlow::Break(e),
        }
    })?;
    if let ControlFlow::Break(e) = flow {
        return Err(crate::Error::io("stdout", e));
    }
    out.flush().map_err(|e| crate::Error::io("stdout", e))?;
    Ok(n)
}
