//! One topic's messages as Arrow columns, laid out from the message's descriptor.
use arrow_array::builder::{
    BinaryBuilder, BooleanBuilder, DurationNanosecondBuilder, Float32Builder, Float64Builder, Int32Builder,
    Int64Builder, NullBufferBuilder, StringBuilder, TimestampNanosecondBuilder, UInt32Builder, UInt64Builder,
};
use arrow_array::{ArrayRef, ListArray, RecordBatch, StringArray, StructArray, TimestampNanosecondArray};
use arrow_buffer::{OffsetBuffer, ScalarBuffer};
use arrow_schema::{DataType, Field, FieldRef, Fields, Schema, SchemaRef, TimeUnit};
use prost_reflect::{
    DynamicMessage, EnumDescriptor, FieldDescriptor, Kind, MapKey, MessageDescriptor, ReflectMessage, Value,
};
use std::borrow::Cow;
use std::sync::Arc;

/// The column of the log's name.
pub const LOG_COLUMN: &str = "log";
/// The column of each message's MCAP log time (Arrow timestamp, ns, UTC).
pub const LOG_TIME_COLUMN: &str = "log_time";
/// Time zone of every timestamp column: protobuf Timestamps are UTC by definition, and one zone
/// for all lets Polars join `log_time` with them.
const UTC: &str = "UTC";

/// What goes into a table beyond the default.
#[derive(Debug, Clone, Copy, Default)]
pub struct TableOptions {
    /// Keep `bytes` fields (images, masks) as binary columns; left out by default.
    pub with_bytes: bool,
}

/// Why a field has no column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LeftOutReason {
    /// A `bytes` field without `with_bytes`.
    Bytes,
    /// A message that contains itself (as google.protobuf.Struct does): no finite Arrow type.
    Recursive,
    /// A message with no field left to show.
    Empty,
}

/// A field the table leaves out, by its dotted name.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct LeftOut {
    pub field: String,
    pub reason: LeftOutReason,
}

/// Builds one topic's table: each message is decoded with its descriptor and appended as a row;
/// [`TopicTable::finish`] hands the rows so far over as a record batch. Singular nested messages
/// are flattened into dotted column names (`left.c0`), a missing one gives nulls; repeated fields
/// are lists (of structs for messages), maps lists of `{key, value}` structs sorted by key;
/// enums their value names; google.protobuf.Timestamp and Duration Arrow timestamps and durations
/// in ns; the wrapper types nullable scalars. Fields with explicit presence that are unset are
/// null; proto3 fields without it hold their default, as protobuf readers return them.
pub struct TopicTable {
    descriptor: MessageDescriptor,
    log: String,
    nodes: Vec<Node>,
    columns: Vec<Column>,
    log_time: TimestampNanosecondBuilder,
    schema: SchemaRef,
    left_out: Vec<LeftOut>,
    rows: usize,
    bytes: usize,
    /// Numbers of the top-level bytes fields left out: skipped on the wire before decoding, so an
    /// image is never copied only to be dropped.
    skip: Vec<u32>,
    scratch: Vec<u8>,
    /// The wire-to-column fast path (wire.rs); None when the message type has groups.
    wire: Option<crate::wire::MsgSpec>,
    /// Test hook: every message through DynamicMessage.
    slow_only: bool,
    /// Messages the fast path decoded (the tests check it is used).
    fast: u64,
}

/// A decoding failure of one message; the caller adds file and position.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct RowError(pub String);

/// Where a top-level column's values come from: a field of the message, or of a singular message
/// field flattened into dotted names.
pub(crate) enum Node {
    Leaf {
        field: FieldDescriptor,
        column: usize,
    },
    Nested {
        field: FieldDescriptor,
        children: Vec<Node>,
    },
}

impl TopicTable {
    /// The table of `descriptor`'s messages from the log named `log`.
    pub fn new(descriptor: MessageDescriptor, log: &str, opts: TableOptions) -> Self {
        let mut cols = Vec::new();
        let mut left_out = Vec::new();
        let mut stack = vec![descriptor.full_name().to_string()];
        let nodes = plan(&descriptor, "", &mut stack, opts, &mut cols, &mut left_out);
        let skip = descriptor
            .fields()
            // A oneof member stays: skipping it could leave set a member it overrode on the wire.
            .filter(|f| f.containing_oneof().is_none())
            .filter(|f| {
                left_out
                    .iter()
                    .any(|l| l.reason == LeftOutReason::Bytes && l.field == f.name())
            })
            .map(|f| f.number())
            .collect();
        let mut fields = vec![
            Field::new(LOG_COLUMN, DataType::Utf8, false),
            Field::new(LOG_TIME_COLUMN, timestamp_type(), false),
        ];
        let mut columns = Vec::with_capacity(cols.len());
        for (name, column, data_type) in cols {
            let mut name = name;
            // A message's own `log` or `log_time` keeps its values under `log_`, `log_time_`.
            while fields.iter().any(|f| f.name() == &name) {
                name.push('_');
            }
            fields.push(Field::new(name, data_type, true));
            columns.push(column);
        }
        let wire = crate::wire::top_spec(&descriptor, &nodes, &columns);
        TopicTable {
            wire,
            slow_only: false,
            fast: 0,
            descriptor,
            log: log.to_string(),
            nodes,
            columns,
            log_time: TimestampNanosecondBuilder::new().with_timezone(UTC),
            schema: Arc::new(Schema::new(fields)),
            left_out,
            rows: 0,
            bytes: 0,
            skip,
            scratch: Vec::new(),
        }
    }

    /// Decodes every message through prost-reflect's DynamicMessage, as before the fast path (the
    /// tests compare the two).
    #[doc(hidden)]
    pub fn slow_only(mut self) -> Self {
        self.slow_only = true;
        self
    }

    /// Messages decoded by the wire fast path so far.
    #[doc(hidden)]
    pub fn fast_count(&self) -> u64 {
        self.fast
    }

    pub fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }

    /// The fields without a column, and why.
    pub fn left_out(&self) -> &[LeftOut] {
        &self.left_out
    }

    /// Rows appended since the last [`TopicTable::finish`].
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Encoded message bytes appended since the last [`TopicTable::finish`] (a bound on what the
    /// buffered columns hold, to size row groups).
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// Decodes one message and appends it as a row. After an error the table is not usable: the
    /// caller stops (a row may be half appended).
    pub fn push(&mut self, log_time: u64, data: &[u8]) -> Result<(), RowError> {
        let t = i64::try_from(log_time).map_err(|_| {
            RowError(format!(
                "log_time {log_time} ns is past what an Arrow timestamp holds"
            ))
        })?;
        let bad = |e: prost::DecodeError| {
            RowError(format!(
                "expected a {} message ({} bytes): {e}",
                self.descriptor.full_name(),
                data.len()
            ))
        };
        if let (Some(spec), false) = (&mut self.wire, self.slow_only) {
            let whole = crate::wire::whole(data);
            if crate::wire::check(spec, data, &whole) {
                crate::wire::push(spec, data, &whole, &mut self.columns)?;
                self.log_time.append_value(t);
                self.rows += 1;
                self.bytes += data.len();
                self.fast += 1;
                return Ok(());
            }
        }
        // Anything the fast path does not take: decoded, or its fault named, by prost-reflect.
        let wire = if self.skip.is_empty() {
            data
        } else {
            strip_fields(data, &self.skip, &mut self.scratch).map_err(bad)?;
            &self.scratch
        };
        let msg = DynamicMessage::decode(self.descriptor.clone(), wire).map_err(bad)?;
        push_nodes(&self.nodes, Some(&msg), &mut self.columns)?;
        self.log_time.append_value(t);
        self.rows += 1;
        self.bytes += data.len();
        Ok(())
    }

    /// The rows appended so far as a batch; the table starts empty again.
    pub fn finish(&mut self) -> RecordBatch {
        let n = self.rows;
        let mut arrays: Vec<ArrayRef> = Vec::with_capacity(self.columns.len() + 2);
        arrays.push(Arc::new(StringArray::from_iter_values(std::iter::repeat_n(
            &self.log, n,
        ))));
        let t: TimestampNanosecondArray = self.log_time.finish();
        arrays.push(Arc::new(t));
        arrays.extend(self.columns.iter_mut().map(Column::finish));
        self.rows = 0;
        self.bytes = 0;
        // The arrays were built from this schema's own types, one value per row each.
        RecordBatch::try_new(self.schema.clone(), arrays).expect("columns match the schema")
    }
}

/// Copies the encoded message `data` into `out` without the top-level fields numbered in `skip`.
/// Field boundaries come from prost's own key and skip functions (which check every length
/// against what remains), so a malformed message fails here as it would in the decoder.
fn strip_fields(mut data: &[u8], skip: &[u32], out: &mut Vec<u8>) -> Result<(), prost::DecodeError> {
    out.clear();
    while !data.is_empty() {
        let field = data;
        let (tag, wire_type) = prost::encoding::decode_key(&mut data)?;
        prost::encoding::skip_field(
            wire_type,
            tag,
            &mut data,
            prost::encoding::DecodeContext::default(),
        )?;
        if !skip.contains(&tag) {
            out.extend_from_slice(&field[..field.len() - data.len()]);
        }
    }
    Ok(())
}

fn timestamp_type() -> DataType {
    DataType::Timestamp(TimeUnit::Nanosecond, Some(UTC.into()))
}

pub(crate) const TIMESTAMP: &str = "google.protobuf.Timestamp";
pub(crate) const DURATION: &str = "google.protobuf.Duration";
pub(crate) const WRAPPERS: &[&str] = &[
    "google.protobuf.DoubleValue",
    "google.protobuf.FloatValue",
    "google.protobuf.Int64Value",
    "google.protobuf.UInt64Value",
    "google.protobuf.Int32Value",
    "google.protobuf.UInt32Value",
    "google.protobuf.BoolValue",
    "google.protobuf.StringValue",
    "google.protobuf.BytesValue",
];

/// Whether a message type becomes one column rather than a nested table.
fn is_scalar_message(m: &MessageDescriptor) -> bool {
    let n = m.full_name();
    n == TIMESTAMP || n == DURATION || WRAPPERS.contains(&n)
}

/// The top-level columns of `m`'s fields: singular messages flattened, the rest one column each.
fn plan(
    m: &MessageDescriptor,
    prefix: &str,
    stack: &mut Vec<String>,
    opts: TableOptions,
    cols: &mut Vec<(String, Column, DataType)>,
    left_out: &mut Vec<LeftOut>,
) -> Vec<Node> {
    let mut nodes = Vec::new();
    for field in declared(m) {
        let name = format!("{prefix}{}", field.name());
        if let (Kind::Message(sub), false, false) = (field.kind(), field.is_list(), field.is_map()) {
            if !is_scalar_message(&sub) {
                if stack.iter().any(|s| s == sub.full_name()) {
                    left_out.push(LeftOut {
                        field: name,
                        reason: LeftOutReason::Recursive,
                    });
                    continue;
                }
                stack.push(sub.full_name().to_string());
                let children = plan(&sub, &format!("{name}."), stack, opts, cols, left_out);
                stack.pop();
                if children.is_empty() {
                    left_out.push(LeftOut {
                        field: name,
                        reason: LeftOutReason::Empty,
                    });
                } else {
                    nodes.push(Node::Nested { field, children });
                }
                continue;
            }
        }
        if let Some((column, data_type)) = field_column(&field, &name, stack, opts, left_out) {
            nodes.push(Node::Leaf {
                field,
                column: cols.len(),
            });
            cols.push((name, column, data_type));
        }
    }
    nodes
}

/// The fields of `m` in the order the .proto declares them (columns read as the schema does).
pub(crate) fn declared(m: &MessageDescriptor) -> Vec<FieldDescriptor> {
    let by_order: Vec<FieldDescriptor> = m
        .descriptor_proto()
        .field
        .iter()
        .filter_map(|f| u32::try_from(f.number()).ok().and_then(|n| m.get_field(n)))
        .collect();
    if by_order.len() == m.fields().len() {
        by_order
    } else {
        m.fields().collect()
    }
}

/// The value of `field` in `m`: None when the field has presence and is unset.
pub(crate) fn field_value<'a>(m: &'a DynamicMessage, field: &FieldDescriptor) -> Option<Cow<'a, Value>> {
    if field.supports_presence() && !m.has_field(field) {
        None
    } else {
        Some(m.get_field(field))
    }
}

fn push_nodes(nodes: &[Node], msg: Option<&DynamicMessage>, columns: &mut [Column]) -> Result<(), RowError> {
    for node in nodes {
        match node {
            Node::Leaf { field, column } => {
                let v = msg.and_then(|m| field_value(m, field));
                columns[*column].push(v.as_deref())?;
            }
            Node::Nested { field, children } => {
                let v = msg.and_then(|m| field_value(m, field));
                match v.as_deref() {
                    Some(Value::Message(sub)) => push_nodes(children, Some(sub), columns)?,
                    None => push_nodes(children, None, columns)?,
                    Some(other) => return Err(mismatch(field.full_name(), "a message", other)),
                }
            }
        }
    }
    Ok(())
}

fn mismatch(what: &str, expected: &str, found: &Value) -> RowError {
    RowError(format!("{what}: expected {expected}, decoded {found:?}"))
}

/// The column of one field: a list for a repeated field, a list of `{key, value}` for a map.
fn field_column(
    field: &FieldDescriptor,
    name: &str,
    stack: &mut Vec<String>,
    opts: TableOptions,
    left_out: &mut Vec<LeftOut>,
) -> Option<(Column, DataType)> {
    if field.is_map() {
        let Kind::Message(entry) = field.kind() else {
            return None;
        };
        let (kf, vf) = (entry.map_entry_key_field(), entry.map_entry_value_field());
        let (key, kt) = value_column(&kf.kind(), &format!("{name}.key"), stack, opts, left_out)?;
        let (value, vt) = value_column(&vf.kind(), &format!("{name}.value"), stack, opts, left_out)?;
        let fields = Fields::from(vec![Field::new("key", kt, false), Field::new("value", vt, true)]);
        let item = Arc::new(Field::new("item", DataType::Struct(fields.clone()), false));
        let data_type = DataType::List(item.clone());
        let entries = Column::Struct {
            fields: None,
            arrow: fields,
            children: vec![key, value],
            nulls: NullBufferBuilder::new(0),
            len: 0,
        };
        return Some((Column::list(entries, item, MapOrList::Map), data_type));
    }
    let (column, data_type) = value_column(&field.kind(), name, stack, opts, left_out)?;
    if field.is_list() {
        let item = Arc::new(Field::new("item", data_type, true));
        let data_type = DataType::List(item.clone());
        return Some((Column::list(column, item, MapOrList::List), data_type));
    }
    Some((column, data_type))
}

/// The column of one value of `kind` (a field's, a list item's or a map entry's).
fn value_column(
    kind: &Kind,
    name: &str,
    stack: &mut Vec<String>,
    opts: TableOptions,
    left_out: &mut Vec<LeftOut>,
) -> Option<(Column, DataType)> {
    Some(match kind {
        Kind::Double => (Column::F64(Float64Builder::new()), DataType::Float64),
        Kind::Float => (Column::F32(Float32Builder::new()), DataType::Float32),
        Kind::Int32 | Kind::Sint32 | Kind::Sfixed32 => (Column::I32(Int32Builder::new()), DataType::Int32),
        Kind::Int64 | Kind::Sint64 | Kind::Sfixed64 => (Column::I64(Int64Builder::new()), DataType::Int64),
        Kind::Uint32 | Kind::Fixed32 => (Column::U32(UInt32Builder::new()), DataType::UInt32),
        Kind::Uint64 | Kind::Fixed64 => (Column::U64(UInt64Builder::new()), DataType::UInt64),
        Kind::Bool => (Column::Bool(BooleanBuilder::new()), DataType::Boolean),
        Kind::String => (Column::Str(StringBuilder::new()), DataType::Utf8),
        Kind::Bytes if opts.with_bytes => (Column::Bin(BinaryBuilder::new()), DataType::Binary),
        Kind::Bytes => {
            left_out.push(LeftOut {
                field: name.to_string(),
                reason: LeftOutReason::Bytes,
            });
            return None;
        }
        Kind::Enum(e) => (Column::Enum(StringBuilder::new(), e.clone()), DataType::Utf8),
        Kind::Message(m) if m.full_name() == TIMESTAMP => (
            Column::Time(TimestampNanosecondBuilder::new().with_timezone(UTC)),
            timestamp_type(),
        ),
        Kind::Message(m) if m.full_name() == DURATION => (
            Column::Duration(DurationNanosecondBuilder::new()),
            DataType::Duration(TimeUnit::Nanosecond),
        ),
        Kind::Message(m) if WRAPPERS.contains(&m.full_name()) => {
            let inner = m.get_field(1)?;
            let (column, data_type) = value_column(&inner.kind(), name, stack, opts, left_out)?;
            (Column::Wrapper(Box::new(column)), data_type)
        }
        Kind::Message(m) => {
            if stack.iter().any(|s| s == m.full_name()) {
                left_out.push(LeftOut {
                    field: name.to_string(),
                    reason: LeftOutReason::Recursive,
                });
                return None;
            }
            stack.push(m.full_name().to_string());
            let mut fields = Vec::new();
            let mut arrow = Vec::new();
            let mut children = Vec::new();
            for f in declared(m) {
                let sub = format!("{name}.{}", f.name());
                if let Some((c, t)) = field_column(&f, &sub, stack, opts, left_out) {
                    arrow.push(Field::new(f.name(), t, true));
                    children.push(c);
                    fields.push(f);
                }
            }
            stack.pop();
            if children.is_empty() {
                left_out.push(LeftOut {
                    field: name.to_string(),
                    reason: LeftOutReason::Empty,
                });
                return None;
            }
            let arrow = Fields::from(arrow);
            (
                Column::Struct {
                    fields: Some(fields),
                    arrow: arrow.clone(),
                    children,
                    nulls: NullBufferBuilder::new(0),
                    len: 0,
                },
                DataType::Struct(arrow),
            )
        }
    })
}

#[derive(Clone, Copy)]
pub(crate) enum MapOrList {
    Map,
    List,
}

/// One Arrow column being built, any depth.
pub(crate) enum Column {
    Bool(BooleanBuilder),
    I32(Int32Builder),
    I64(Int64Builder),
    U32(UInt32Builder),
    U64(UInt64Builder),
    F32(Float32Builder),
    F64(Float64Builder),
    Str(StringBuilder),
    Bin(BinaryBuilder),
    Enum(StringBuilder, EnumDescriptor),
    Time(TimestampNanosecondBuilder),
    Duration(DurationNanosecondBuilder),
    /// google.protobuf.*Value: its field 1.
    Wrapper(Box<Column>),
    List {
        item: Box<Column>,
        field: FieldRef,
        kind: MapOrList,
        offsets: Vec<i32>,
        nulls: NullBufferBuilder,
    },
    /// A message (`fields` its descriptors), or a map entry (`fields` None: key and value).
    Struct {
        fields: Option<Vec<FieldDescriptor>>,
        arrow: Fields,
        children: Vec<Column>,
        nulls: NullBufferBuilder,
        len: usize,
    },
}

impl Column {
    fn list(item: Column, field: FieldRef, kind: MapOrList) -> Column {
        Column::List {
            item: Box::new(item),
            field,
            kind,
            offsets: vec![0],
            nulls: NullBufferBuilder::new(0),
        }
    }

    /// Appends one value; None is a null.
    pub(crate) fn push(&mut self, v: Option<&Value>) -> Result<(), RowError> {
        let Some(v) = v else {
            self.push_null();
            return Ok(());
        };
        match (self, v) {
            (Column::Bool(b), Value::Bool(x)) => b.append_value(*x),
            (Column::I32(b), Value::I32(x)) => b.append_value(*x),
            (Column::I64(b), Value::I64(x)) => b.append_value(*x),
            (Column::U32(b), Value::U32(x)) => b.append_value(*x),
            (Column::U64(b), Value::U64(x)) => b.append_value(*x),
            (Column::F32(b), Value::F32(x)) => b.append_value(*x),
            (Column::F64(b), Value::F64(x)) => b.append_value(*x),
            (Column::Str(b), Value::String(x)) => b.append_value(x),
            (Column::Bin(b), Value::Bytes(x)) => b.append_value(x),
            (Column::Enum(b, e), Value::EnumNumber(n)) => match e.get_value(*n) {
                Some(value) => b.append_value(value.name()),
                // A number the schema does not name (a newer writer's): kept as its digits.
                None => b.append_value(n.to_string()),
            },
            (Column::Time(b), Value::Message(m)) => {
                let (s, ns) = seconds_nanos(m);
                b.append_value(time_ns(TIMESTAMP, s, ns)?);
            }
            (Column::Duration(b), Value::Message(m)) => {
                let (s, ns) = seconds_nanos(m);
                b.append_value(time_ns(DURATION, s, ns)?);
            }
            (Column::Wrapper(c), Value::Message(m)) => {
                let inner = m.descriptor().get_field(1);
                match inner {
                    Some(f) => c.push(Some(&m.get_field(&f)))?,
                    None => c.push(None)?,
                }
            }
            (
                Column::List {
                    item,
                    kind: MapOrList::List,
                    offsets,
                    nulls,
                    ..
                },
                Value::List(vs),
            ) => {
                for x in vs {
                    item.push(Some(x))?;
                }
                push_offset(offsets, vs.len())?;
                nulls.append_non_null();
            }
            (
                Column::List {
                    item,
                    kind: MapOrList::Map,
                    offsets,
                    nulls,
                    ..
                },
                Value::Map(map),
            ) => {
                let Column::Struct {
                    children,
                    nulls: entry_nulls,
                    len,
                    ..
                } = item.as_mut()
                else {
                    return Err(RowError("map column without entries".into()));
                };
                let mut entries: Vec<(&MapKey, &Value)> = map.iter().collect();
                entries.sort_by(|a, b| a.0.cmp(b.0));
                for (k, x) in &entries {
                    let key = match k {
                        MapKey::Bool(b) => Value::Bool(*b),
                        MapKey::I32(i) => Value::I32(*i),
                        MapKey::I64(i) => Value::I64(*i),
                        MapKey::U32(i) => Value::U32(*i),
                        MapKey::U64(i) => Value::U64(*i),
                        MapKey::String(s) => Value::String(s.clone()),
                    };
                    children[0].push(Some(&key))?;
                    children[1].push(Some(x))?;
                    entry_nulls.append_non_null();
                    *len += 1;
                }
                push_offset(offsets, entries.len())?;
                nulls.append_non_null();
            }
            (
                Column::Struct {
                    fields: Some(fields),
                    children,
                    nulls,
                    len,
                    ..
                },
                Value::Message(m),
            ) => {
                for (f, c) in fields.iter().zip(children.iter_mut()) {
                    let v = field_value(m, f);
                    c.push(v.as_deref())?;
                }
                nulls.append_non_null();
                *len += 1;
            }
            (c, v) => return Err(mismatch("column", c.expects(), v)),
        }
        Ok(())
    }

    fn push_null(&mut self) {
        match self {
            Column::Bool(b) => b.append_null(),
            Column::I32(b) => b.append_null(),
            Column::I64(b) => b.append_null(),
            Column::U32(b) => b.append_null(),
            Column::U64(b) => b.append_null(),
            Column::F32(b) => b.append_null(),
            Column::F64(b) => b.append_null(),
            Column::Str(b) | Column::Enum(b, _) => b.append_null(),
            Column::Bin(b) => b.append_null(),
            Column::Time(b) => b.append_null(),
            Column::Duration(b) => b.append_null(),
            Column::Wrapper(c) => c.push_null(),
            Column::List { offsets, nulls, .. } => {
                let last = offsets.last().copied().unwrap_or(0);
                offsets.push(last);
                nulls.append_null();
            }
            Column::Struct {
                children, nulls, len, ..
            } => {
                for c in children {
                    c.push_null();
                }
                nulls.append_null();
                *len += 1;
            }
        }
    }

    pub(crate) fn expects(&self) -> &'static str {
        match self {
            Column::Bool(_) => "a bool",
            Column::I32(_) => "an int32",
            Column::I64(_) => "an int64",
            Column::U32(_) => "a uint32",
            Column::U64(_) => "a uint64",
            Column::F32(_) => "a float",
            Column::F64(_) => "a double",
            Column::Str(_) => "a string",
            Column::Bin(_) => "bytes",
            Column::Enum(..) => "an enum",
            Column::Time(_) | Column::Duration(_) | Column::Wrapper(_) | Column::Struct { .. } => "a message",
            Column::List {
                kind: MapOrList::Map, ..
            } => "a map",
            Column::List { .. } => "a list",
        }
    }

    fn finish(&mut self) -> ArrayRef {
        match self {
            Column::Bool(b) => Arc::new(b.finish()),
            Column::I32(b) => Arc::new(b.finish()),
            Column::I64(b) => Arc::new(b.finish()),
            Column::U32(b) => Arc::new(b.finish()),
            Column::U64(b) => Arc::new(b.finish()),
            Column::F32(b) => Arc::new(b.finish()),
            Column::F64(b) => Arc::new(b.finish()),
            Column::Str(b) | Column::Enum(b, _) => Arc::new(b.finish()),
            Column::Bin(b) => Arc::new(b.finish()),
            Column::Time(b) => Arc::new(b.finish()),
            Column::Duration(b) => Arc::new(b.finish()),
            Column::Wrapper(c) => c.finish(),
            Column::List {
                item,
                field,
                offsets,
                nulls,
                ..
            } => {
                let values = item.finish();
                let offs = std::mem::replace(offsets, vec![0]);
                Arc::new(ListArray::new(
                    field.clone(),
                    OffsetBuffer::new(ScalarBuffer::from(offs)),
                    values,
                    nulls.finish(),
                ))
            }
            Column::Struct {
                arrow,
                children,
                nulls,
                len,
                ..
            } => {
                let arrays = children.iter_mut().map(Column::finish).collect();
                let n = std::mem::take(len);
                Arc::new(
                    StructArray::try_new_with_length(arrow.clone(), arrays, nulls.finish(), n)
                        .expect("children as long as the struct"),
                )
            }
        }
    }
}

/// A Timestamp's or Duration's (`what`) seconds and nanos as ns.
pub(crate) fn time_ns(what: &str, s: i64, ns: i64) -> Result<i64, RowError> {
    s.checked_mul(1_000_000_000).and_then(|t| t.checked_add(ns)).ok_or_else(|| {
        if what == TIMESTAMP {
            RowError(format!(
                "{TIMESTAMP} {s} s {ns} ns is outside what an Arrow timestamp in ns holds (years 1677 to 2262)"
            ))
        } else {
            RowError(format!("{DURATION} {s} s {ns} ns does not fit 64-bit ns"))
        }
    })
}

/// Fields 1 (seconds) and 2 (nanos) of a Timestamp or Duration.
fn seconds_nanos(m: &DynamicMessage) -> (i64, i64) {
    let d = m.descriptor();
    let s = d
        .get_field(1)
        .map(|f| m.get_field(&f).as_i64().unwrap_or(0))
        .unwrap_or(0);
    let ns = d
        .get_field(2)
        .map(|f| m.get_field(&f).as_i32().unwrap_or(0))
        .unwrap_or(0);
    (s, i64::from(ns))
}

pub(crate) fn push_offset(offsets: &mut Vec<i32>, n: usize) -> Result<(), RowError> {
    let last = offsets.last().copied().unwrap_or(0);
    let next = i32::try_from(n)
        .ok()
        .and_then(|n| last.checked_add(n))
        .ok_or_else(|| RowError("more than 2^31 list items in one row group".into()))?;
    offsets.push(next);
    Ok(())
}
