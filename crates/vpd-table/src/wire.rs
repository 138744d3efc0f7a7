//! The fast path of [`crate::TopicTable::push`]: protobuf wire data decoded straight into the
//! Arrow columns, with no `DynamicMessage` in between (that one allocates a map and a value per
//! field of every message; this path allocates nothing per message once its scratch has grown).
//!
//! Each message is read twice: [`check`] walks it, nested messages included, and says whether
//! this path decodes it exactly as prost-reflect would; only then [`push`] appends it. Anything
//! else — malformed data, a wire type the field does not take, invalid UTF-8, groups, maps, two
//! members of one oneof, a recursive or empty message that has no column — goes to the
//! `DynamicMessage` path, which decodes it or names what is wrong. So the two paths cannot
//! disagree on what a message means, and a row is never half appended by this one.
//!
//! Protobuf's rules kept here: the last occurrence of a singular scalar wins; occurrences of a
//! singular message merge (decoding their bytes one after the other is that merge); repeated
//! scalars may come packed or not; unknown fields are skipped; fields without explicit presence
//! that are absent hold their default, those with presence are null.
use crate::table::{push_offset, time_ns, Column, MapOrList, Node, RowError, DURATION, TIMESTAMP, WRAPPERS};
use prost_reflect::{FieldDescriptor, Kind, MessageDescriptor, Value};
use std::collections::HashMap;

/// Where one field occurrence's value lies in the message buffer: `start..end` is the varint, the
/// fixed bytes or the length-delimited payload.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Span {
    wt: u8,
    start: usize,
    end: usize,
}

const VARINT: u8 = 0;
const FIXED64: u8 = 1;
const LEN: u8 = 2;
const FIXED32: u8 = 5;

/// How a scalar is encoded and which column it goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    F64,
    F32,
    I32,
    I64,
    U32,
    U64,
    S32,
    S64,
    Fx32,
    Fx64,
    Sfx32,
    Sfx64,
    Bool,
    Enum,
    Str,
    Bin,
}

impl Scalar {
    fn of(kind: &Kind) -> Option<Scalar> {
        Some(match kind {
            Kind::Double => Scalar::F64,
            Kind::Float => Scalar::F32,
            Kind::Int32 => Scalar::I32,
            Kind::Int64 => Scalar::I64,
            Kind::Uint32 => Scalar::U32,
            Kind::Uint64 => Scalar::U64,
            Kind::Sint32 => Scalar::S32,
            Kind::Sint64 => Scalar::S64,
            Kind::Fixed32 => Scalar::Fx32,
            Kind::Fixed64 => Scalar::Fx64,
            Kind::Sfixed32 => Scalar::Sfx32,
            Kind::Sfixed64 => Scalar::Sfx64,
            Kind::Bool => Scalar::Bool,
            Kind::Enum(_) => Scalar::Enum,
            Kind::String => Scalar::Str,
            Kind::Bytes => Scalar::Bin,
            Kind::Message(_) => return None,
        })
    }

    fn wire_type(self) -> u8 {
        match self {
            Scalar::F64 | Scalar::Fx64 | Scalar::Sfx64 => FIXED64,
            Scalar::F32 | Scalar::Fx32 | Scalar::Sfx32 => FIXED32,
            Scalar::Str | Scalar::Bin => LEN,
            _ => VARINT,
        }
    }

    fn packable(self) -> bool {
        !matches!(self, Scalar::Str | Scalar::Bin)
    }
}

/// What one column holds per value.
enum Val {
    Scalar(Scalar),
    /// google.protobuf.Timestamp or Duration: seconds (1) and nanos (2).
    Time,
    /// A wrapper type: its field 1, `default` when the wrapper is set but the value absent.
    Wrapper(Scalar, Value),
    /// A message as a struct column (its children).
    Message(Box<MsgSpec>),
}

enum Slot {
    /// A field with a column: `col` indexes the level's columns (the table's at the top and in
    /// flattened messages, the struct's children inside a struct).
    Column {
        col: usize,
        val: Val,
        list: bool,
        /// The value of an absent field without explicit presence (None: null when absent).
        default: Option<Value>,
    },
    /// A singular message flattened into the level's columns.
    Nested(Box<MsgSpec>),
    /// A bytes field without a column: its occurrences are checked, not read.
    Ignored,
    /// A map with a column: a message holding entries goes to the DynamicMessage path; without,
    /// the column gets an empty list.
    Map(usize),
    /// A field this path does not decode (a map, a message without columns): a message holding it
    /// goes to the DynamicMessage path.
    Slow,
}

/// The fields of one message type, with the scratch of the message being read.
pub(crate) struct MsgSpec {
    /// Slot of each field number below 128, plus one (0: unknown field).
    small: Vec<u16>,
    large: HashMap<u32, usize>,
    slots: Vec<Slot>,
    /// Per slot, its oneof's index at this level.
    oneof: Vec<Option<u16>>,
    /// Scratch: per slot, its occurrences in the message being read.
    occ: Vec<Vec<Span>>,
    /// Scratch: per oneof, the slot seen (plus one).
    seen: Vec<u16>,
}

impl MsgSpec {
    fn new(slots: Vec<(FieldDescriptor, Slot)>) -> MsgSpec {
        let mut small = vec![0u16; 128];
        let mut large = HashMap::new();
        let mut oneof_names: Vec<String> = Vec::new();
        let mut oneof = Vec::with_capacity(slots.len());
        for (i, (f, _)) in slots.iter().enumerate() {
            if f.number() < 128 {
                small[f.number() as usize] = i as u16 + 1;
            } else {
                large.insert(f.number(), i);
            }
            oneof.push(f.containing_oneof().map(|o| {
                let name = o.name().to_string();
                match oneof_names.iter().position(|n| *n == name) {
                    Some(j) => j as u16,
                    None => {
                        oneof_names.push(name);
                        (oneof_names.len() - 1) as u16
                    }
                }
            }));
        }
        let n = slots.len();
        MsgSpec {
            small,
            large,
            slots: slots.into_iter().map(|(_, s)| s).collect(),
            oneof,
            occ: vec![Vec::new(); n],
            seen: vec![0; oneof_names.len()],
        }
    }

    fn slot(&self, number: u32) -> Option<usize> {
        if number < 128 {
            match self.small[number as usize] {
                0 => None,
                i => Some(i as usize - 1),
            }
        } else {
            self.large.get(&number).copied()
        }
    }
}

/// The spec of a table's top level (`nodes` over `columns`); None when the message type has a
/// field this path cannot take at all (groups), so every message goes the DynamicMessage way.
pub(crate) fn top_spec(m: &MessageDescriptor, nodes: &[Node], columns: &[Column]) -> Option<MsgSpec> {
    let mut slots = Vec::new();
    for f in m.fields() {
        if f.is_group() {
            return None;
        }
        let node = nodes.iter().find(|n| match n {
            Node::Leaf { field, .. } | Node::Nested { field, .. } => field.number() == f.number(),
        });
        let slot = match node {
            Some(Node::Leaf { column, .. }) => column_slot(&f, *column, &columns[*column])?,
            Some(Node::Nested { field, children }) => {
                let Kind::Message(sub) = field.kind() else {
                    return None;
                };
                Slot::Nested(Box::new(top_spec(&sub, children, columns)?))
            }
            None => ignored(&f),
        };
        slots.push((f, slot));
    }
    Some(MsgSpec::new(slots))
}

fn ignored(f: &FieldDescriptor) -> Slot {
    if matches!(f.kind(), Kind::Bytes) {
        Slot::Ignored
    } else {
        Slot::Slow
    }
}

/// The slot of field `f` whose column is `column` (at index `col` of its level).
fn column_slot(f: &FieldDescriptor, col: usize, column: &Column) -> Option<Slot> {
    if f.is_map() {
        return Some(Slot::Map(col));
    }
    let list = f.is_list();
    let value_column = match (list, column) {
        (
            true,
            Column::List {
                item,
                kind: MapOrList::List,
                ..
            },
        ) => item.as_ref(),
        (true, _) => return None,
        (false, c) => c,
    };
    let val = value_spec(&f.kind(), value_column)?;
    let default = (!list && !f.supports_presence()).then(|| f.default_value());
    Some(Slot::Column {
        col,
        val,
        list,
        default,
    })
}

fn value_spec(kind: &Kind, column: &Column) -> Option<Val> {
    if let Some(s) = Scalar::of(kind) {
        return Some(Val::Scalar(s));
    }
    let Kind::Message(m) = kind else {
        return None;
    };
    let name = m.full_name();
    if name == TIMESTAMP || name == DURATION {
        return Some(Val::Time);
    }
    if WRAPPERS.contains(&name) {
        let inner = m.get_field(1)?;
        return Some(Val::Wrapper(
            Scalar::of(&inner.kind())?,
            inner.kind().default_value(),
        ));
    }
    let Column::Struct {
        fields: Some(fields),
        children,
        ..
    } = column
    else {
        return None;
    };
    let mut slots = Vec::new();
    for f in m.fields() {
        if f.is_group() {
            return None;
        }
        let slot = match fields.iter().position(|x| x.number() == f.number()) {
            Some(i) => column_slot(&f, i, &children[i])?,
            None => ignored(&f),
        };
        slots.push((f, slot));
    }
    Some(Val::Message(Box::new(MsgSpec::new(slots))))
}

/// A varint at `*p` (prost's rules: at most 10 bytes, the tenth at most 1).
#[inline]
fn varint(d: &[u8], p: &mut usize, end: usize) -> Option<u64> {
    let mut v = 0u64;
    for i in 0..10 {
        if *p >= end {
            return None;
        }
        let b = d[*p];
        *p += 1;
        if i == 9 && b > 1 {
            return None;
        }
        v |= u64::from(b & 0x7f) << (7 * i);
        if b < 0x80 {
            return Some(v);
        }
    }
    None
}

/// The field at `*p` (before `end`): its number and where its value lies. None: malformed, a
/// group, or a wire type protobuf does not define.
#[inline]
fn next_field(d: &[u8], p: &mut usize, end: usize) -> Option<(u32, Span)> {
    let key = varint(d, p, end)?;
    let number = u32::try_from(key >> 3)
        .ok()
        .filter(|n| (1..1 << 29).contains(n))?;
    let wt = (key & 7) as u8;
    let start = *p;
    match wt {
        VARINT => {
            varint(d, p, end)?;
        }
        FIXED64 => *p = start.checked_add(8).filter(|&e| e <= end)?,
        FIXED32 => *p = start.checked_add(4).filter(|&e| e <= end)?,
        LEN => {
            let len = usize::try_from(varint(d, p, end)?).ok()?;
            let s = *p;
            *p = s.checked_add(len).filter(|&e| e <= end)?;
            return Some((
                number,
                Span {
                    wt,
                    start: s,
                    end: *p,
                },
            ));
        }
        _ => return None,
    }
    Some((number, Span { wt, start, end: *p }))
}

/// Reads the occurrences of the fields of `spec`'s message (the concatenation of `spans`) into its
/// scratch. False when this path does not take the message.
fn scan(spec: &mut MsgSpec, d: &[u8], spans: &[Span]) -> bool {
    for o in &mut spec.occ {
        o.clear();
    }
    for s in &mut spec.seen {
        *s = 0;
    }
    for sp in spans {
        let mut p = sp.start;
        while p < sp.end {
            let Some((number, f)) = next_field(d, &mut p, sp.end) else {
                return false;
            };
            let Some(i) = spec.slot(number) else {
                continue;
            };
            let ok = match &spec.slots[i] {
                Slot::Column { val, list, .. } => match val {
                    Val::Scalar(s) => f.wt == s.wire_type() || (*list && s.packable() && f.wt == LEN),
                    _ => f.wt == LEN,
                },
                Slot::Nested(_) | Slot::Ignored => f.wt == LEN,
                Slot::Slow | Slot::Map(_) => false,
            };
            if !ok {
                return false;
            }
            if let Some(g) = spec.oneof[i] {
                // Two members of one oneof: the later clears the earlier, which DynamicMessage
                // does and this path does not follow.
                let seen = &mut spec.seen[g as usize];
                if *seen != 0 && *seen as usize != i + 1 {
                    return false;
                }
                *seen = i as u16 + 1;
            }
            spec.occ[i].push(f);
        }
    }
    true
}

/// Whether this path decodes the message `spans` of `spec` exactly as DynamicMessage would.
pub(crate) fn check(spec: &mut MsgSpec, d: &[u8], spans: &[Span]) -> bool {
    if !scan(spec, d, spans) {
        return false;
    }
    let MsgSpec { slots, occ, .. } = spec;
    for (slot, occ) in slots.iter_mut().zip(occ.iter()) {
        if occ.is_empty() {
            continue;
        }
        let ok = match slot {
            Slot::Column { val, list, .. } => match val {
                Val::Scalar(s) => occ.iter().all(|sp| check_scalar(*s, d, *sp)),
                Val::Time => check_small(d, occ, [Some(Scalar::I64), Some(Scalar::I32)]),
                Val::Wrapper(s, _) => check_small(d, occ, [Some(*s), None]),
                Val::Message(sub) if *list => occ.iter().all(|sp| check(sub, d, std::slice::from_ref(sp))),
                Val::Message(sub) => check(sub, d, occ),
            },
            Slot::Nested(sub) => check(sub, d, occ),
            Slot::Ignored => true,
            Slot::Slow | Slot::Map(_) => false,
        };
        if !ok {
            return false;
        }
    }
    true
}

/// A scalar occurrence (packed when length-delimited and not a string or bytes).
fn check_scalar(s: Scalar, d: &[u8], sp: Span) -> bool {
    match s {
        Scalar::Str => std::str::from_utf8(&d[sp.start..sp.end]).is_ok(),
        Scalar::Bin => true,
        _ if sp.wt != LEN => true,
        _ => match s.wire_type() {
            FIXED64 => (sp.end - sp.start).is_multiple_of(8),
            FIXED32 => (sp.end - sp.start).is_multiple_of(4),
            _ => {
                let mut p = sp.start;
                while p < sp.end {
                    if varint(d, &mut p, sp.end).is_none() {
                        return false;
                    }
                }
                true
            }
        },
    }
}

/// A Timestamp, Duration or wrapper: fields 1 and 2 of the given kinds, the rest skipped.
fn check_small(d: &[u8], spans: &[Span], kinds: [Option<Scalar>; 2]) -> bool {
    for sp in spans {
        let mut p = sp.start;
        while p < sp.end {
            let Some((number, f)) = next_field(d, &mut p, sp.end) else {
                return false;
            };
            if let Some(Some(s)) = kinds.get(number as usize - 1) {
                if f.wt != s.wire_type() || !check_scalar(*s, d, f) {
                    return false;
                }
            }
        }
    }
    true
}

/// The last occurrences of fields 1 and 2 in a small message.
fn small_fields(d: &[u8], spans: &[Span]) -> [Option<Span>; 2] {
    let mut out = [None, None];
    for sp in spans {
        let mut p = sp.start;
        while p < sp.end {
            let Some((number, f)) = next_field(d, &mut p, sp.end) else {
                break;
            };
            if number == 1 || number == 2 {
                out[number as usize - 1] = Some(f);
            }
        }
    }
    out
}

fn bad(what: &str) -> RowError {
    RowError(format!("{what}: the wire data changed between check and decode"))
}

/// The `N` bytes at `*p` (advanced past them), which must end by `end`.
#[inline]
fn fixed<const N: usize>(d: &[u8], p: &mut usize, end: usize) -> Result<[u8; N], RowError> {
    let e = p
        .checked_add(N)
        .filter(|&e| e <= end)
        .ok_or_else(|| bad("fixed-size value"))?;
    let mut b = [0u8; N];
    b.copy_from_slice(&d[*p..e]);
    *p = e;
    Ok(b)
}

/// Appends the scalar at `*p` (advanced past it) to `col`.
#[inline]
fn push_one(col: &mut Column, s: Scalar, d: &[u8], p: &mut usize, end: usize) -> Result<(), RowError> {
    let v = |p: &mut usize| varint(d, p, end).ok_or_else(|| bad("varint"));
    match (col, s) {
        (Column::F64(b), Scalar::F64) => {
            b.append_value(f64::from_le_bytes(fixed(d, p, end)?));
        }
        (Column::F32(b), Scalar::F32) => {
            b.append_value(f32::from_le_bytes(fixed(d, p, end)?));
        }
        (Column::I32(b), Scalar::I32) => b.append_value(v(p)? as i32),
        (Column::I32(b), Scalar::S32) => {
            let u = v(p)? as u32;
            b.append_value((u >> 1) as i32 ^ -((u & 1) as i32));
        }
        (Column::I32(b), Scalar::Sfx32) => {
            b.append_value(i32::from_le_bytes(fixed(d, p, end)?));
        }
        (Column::I64(b), Scalar::I64) => b.append_value(v(p)? as i64),
        (Column::I64(b), Scalar::S64) => {
            let u = v(p)?;
            b.append_value((u >> 1) as i64 ^ -((u & 1) as i64));
        }
        (Column::I64(b), Scalar::Sfx64) => {
            b.append_value(i64::from_le_bytes(fixed(d, p, end)?));
        }
        (Column::U32(b), Scalar::U32) => b.append_value(v(p)? as u32),
        (Column::U32(b), Scalar::Fx32) => {
            b.append_value(u32::from_le_bytes(fixed(d, p, end)?));
        }
        (Column::U64(b), Scalar::U64) => b.append_value(v(p)?),
        (Column::U64(b), Scalar::Fx64) => {
            b.append_value(u64::from_le_bytes(fixed(d, p, end)?));
        }
        (Column::Bool(b), Scalar::Bool) => b.append_value(v(p)? != 0),
        (Column::Enum(b, e), Scalar::Enum) => {
            let n = v(p)? as i32;
            match e.get_value(n) {
                Some(value) => b.append_value(value.name()),
                // A number the schema does not name (a newer writer's): kept as its digits.
                None => b.append_value(n.to_string()),
            }
        }
        (Column::Str(b), Scalar::Str) => {
            let s = std::str::from_utf8(&d[*p..end]).map_err(|_| bad("string"))?;
            b.append_value(s);
            *p = end;
        }
        (Column::Bin(b), Scalar::Bin) => {
            b.append_value(&d[*p..end]);
            *p = end;
        }
        (c, _) => {
            return Err(RowError(format!(
                "column holds {}, the field another kind",
                c.expects()
            )))
        }
    }
    Ok(())
}

/// Appends the value of one (singular) field from its occurrences.
fn push_value(col: &mut Column, val: &mut Val, d: &[u8], occ: &[Span]) -> Result<(), RowError> {
    let Some(last) = occ.last() else {
        return Err(bad("field"));
    };
    match val {
        Val::Scalar(s) => push_one(col, *s, d, &mut last.start.clone(), last.end),
        Val::Time => {
            let [s, ns] = small_fields(d, occ);
            let s = match s {
                Some(sp) => varint(d, &mut sp.start.clone(), sp.end).ok_or_else(|| bad("seconds"))? as i64,
                None => 0,
            };
            let ns = match ns {
                Some(sp) => {
                    i64::from(varint(d, &mut sp.start.clone(), sp.end).ok_or_else(|| bad("nanos"))? as i32)
                }
                None => 0,
            };
            match col {
                Column::Time(b) => b.append_value(time_ns(TIMESTAMP, s, ns)?),
                Column::Duration(b) => b.append_value(time_ns(DURATION, s, ns)?),
                c => {
                    return Err(RowError(format!(
                        "column holds {}, the field a time",
                        c.expects()
                    )))
                }
            }
            Ok(())
        }
        Val::Wrapper(s, default) => {
            let Column::Wrapper(inner) = col else {
                return Err(RowError(format!(
                    "column holds {}, the field a wrapper",
                    col.expects()
                )));
            };
            match small_fields(d, occ)[0] {
                Some(sp) => push_one(inner, *s, d, &mut sp.start.clone(), sp.end),
                None => inner.push(Some(default)),
            }
        }
        Val::Message(sub) => {
            let Column::Struct {
                children, nulls, len, ..
            } = col
            else {
                return Err(RowError(format!(
                    "column holds {}, the field a message",
                    col.expects()
                )));
            };
            push(sub, d, occ, children)?;
            nulls.append_non_null();
            *len += 1;
            Ok(())
        }
    }
}

/// Appends the message `spans` of `spec` to the level's columns `cols` (after [`check`]).
pub(crate) fn push(
    spec: &mut MsgSpec,
    d: &[u8],
    spans: &[Span],
    cols: &mut [Column],
) -> Result<(), RowError> {
    if !scan(spec, d, spans) {
        return Err(bad("message"));
    }
    let MsgSpec { slots, occ, .. } = spec;
    for (slot, occ) in slots.iter_mut().zip(occ.iter()) {
        match slot {
            Slot::Column {
                col,
                val,
                list: false,
                default,
            } => {
                let c = &mut cols[*col];
                if !occ.is_empty() {
                    push_value(c, val, d, occ)?;
                } else if let Some(v) = default {
                    c.push(Some(v))?;
                } else {
                    c.push(None)?;
                }
            }
            Slot::Column {
                col, val, list: true, ..
            } => {
                let Column::List {
                    item, offsets, nulls, ..
                } = &mut cols[*col]
                else {
                    return Err(bad("list"));
                };
                let mut n = 0usize;
                for sp in occ {
                    match val {
                        Val::Scalar(s) if sp.wt == LEN && s.packable() => {
                            let mut p = sp.start;
                            while p < sp.end {
                                push_one(item, *s, d, &mut p, sp.end)?;
                                n += 1;
                            }
                        }
                        _ => {
                            push_value(item, val, d, std::slice::from_ref(sp))?;
                            n += 1;
                        }
                    }
                }
                push_offset(offsets, n)?;
                nulls.append_non_null();
            }
            Slot::Nested(sub) if occ.is_empty() => push_nulls(sub, cols)?,
            Slot::Nested(sub) => push(sub, d, occ, cols)?,
            Slot::Map(col) => cols[*col].push(Some(&Value::Map(HashMap::new())))?,
            Slot::Ignored | Slot::Slow => {}
        }
    }
    Ok(())
}

/// A flattened message that is absent: null in each of its columns.
fn push_nulls(spec: &MsgSpec, cols: &mut [Column]) -> Result<(), RowError> {
    for slot in &spec.slots {
        match slot {
            Slot::Column { col, .. } => cols[*col].push(None)?,
            Slot::Nested(sub) => push_nulls(sub, cols)?,
            Slot::Map(col) => cols[*col].push(None)?,
            Slot::Ignored | Slot::Slow => {}
        }
    }
    Ok(())
}

/// The whole of a top-level message.
pub(crate) fn whole(data: &[u8]) -> [Span; 1] {
    [Span {
        wt: LEN,
        start: 0,
        end: data.len(),
    }]
}
