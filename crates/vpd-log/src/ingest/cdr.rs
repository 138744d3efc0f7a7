//! A CDR (XCDR1, as ROS 2 writes) decoder driven by parsed message definitions: decodes any
//! message into a [`Value`] tree, borrowing byte arrays from the input.

use super::ros2msg::{Arity, Field, FieldType, MessageDefs, Primitive};

#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    Bool(bool),
    Int(i64),
    UInt(u64),
    Float(f64),
    Str(String),
    /// `uint8[]`, `byte[]` and `char[]`: borrowed from the message.
    Bytes(&'a [u8]),
    Array(Vec<Value<'a>>),
    Struct(Vec<(String, Value<'a>)>),
}

impl<'a> Value<'a> {
    pub fn get(&self, name: &str) -> Option<&Value<'a>> {
        match self {
            Value::Struct(fs) => fs.iter().find(|(n, _)| n == name).map(|(_, v)| v),
            _ => None,
        }
    }
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Float(f) => Some(f),
            Value::Int(i) => Some(i as f64),
            Value::UInt(u) => Some(u as f64),
            _ => None,
        }
    }
    pub fn as_u64(&self) -> Option<u64> {
        match *self {
            Value::UInt(u) => Some(u),
            Value::Int(i) if i >= 0 => Some(i as u64),
            _ => None,
        }
    }
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
    pub fn as_bytes(&self) -> Option<&'a [u8]> {
        match *self {
            Value::Bytes(b) => Some(b),
            _ => None,
        }
    }
    pub fn as_array(&self) -> Option<&[Value<'a>]> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }
    /// Path lookup: `header.stamp.sec`.
    pub fn path(&self, path: &str) -> Option<&Value<'a>> {
        path.split('.').try_fold(self, |v, p| v.get(p))
    }
}

struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
    /// Values still allowed in this message: bounds the tree a definition of nested empty
    /// structs or fixed arrays (which take no bytes) could make.
    budget: usize,
}

/// Values one message may decode into beyond one per byte of the message.
const VALUE_SLACK: usize = 1 << 16;

impl<'a> Cursor<'a> {
    fn align(&mut self, n: usize) {
        // Alignment is relative to the end of the 4-byte encapsulation header.
        let rel = self.pos - 4;
        let pad = (n - rel % n) % n;
        self.pos = self.pos.saturating_add(pad);
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        if n > self.remaining() {
            return Err(format!(
                "CDR data ends at byte {} but {} more were needed at byte {}",
                self.buf.len(),
                n,
                self.pos
            ));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn read<const N: usize>(&mut self) -> Result<[u8; N], String> {
        self.align(N);
        let mut b: [u8; N] = self.take(N)?.try_into().unwrap();
        if !self.little {
            b.reverse();
        }
        Ok(b)
    }
    fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.pos)
    }
    /// Counts `n` values against the message's budget.
    fn spend(&mut self, n: usize) -> Result<(), String> {
        self.budget = self.budget.checked_sub(n).ok_or_else(|| {
            format!(
                "the message ({} bytes) decodes into more than {} values: the definition nests too many elements",
                self.buf.len(),
                self.buf.len().saturating_add(VALUE_SLACK)
            )
        })?;
        Ok(())
    }
    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.read::<4>()?))
    }
}

/// Decodes one CDR message of the definitions' root type.
pub fn decode<'a>(defs: &MessageDefs, data: &'a [u8]) -> Result<Value<'a>, String> {
    if data.len() < 4 {
        return Err(format!(
            "CDR message of {} bytes is shorter than its 4-byte header",
            data.len()
        ));
    }
    let little = match data[1] {
        0x01 | 0x03 => true,
        0x00 | 0x02 => false,
        k => return Err(format!("unknown CDR encapsulation kind 0x{k:02x}")),
    };
    let mut c = Cursor {
        buf: data,
        pos: 4,
        little,
        budget: data.len().saturating_add(VALUE_SLACK),
    };
    decode_struct(defs, &defs.root, &mut c, 0)
}

fn decode_struct<'a>(
    defs: &MessageDefs,
    ty: &str,
    c: &mut Cursor<'a>,
    depth: usize,
) -> Result<Value<'a>, String> {
    if depth > 64 {
        return Err(format!("type {ty} nests more than 64 levels deep"));
    }
    let fields: &Vec<Field> = defs
        .types
        .get(ty)
        .ok_or_else(|| format!("no definition for {ty}"))?;
    c.spend(fields.len().saturating_add(1))?;
    let mut out = Vec::with_capacity(fields.len());
    for f in fields {
        let v = match (&f.arity, &f.ty) {
            (Arity::Single, t) => decode_one(defs, t, c, depth)?,
            (arity, t) => {
                let n = match arity {
                    Arity::Fixed(n) => *n,
                    _ => c.u32()? as usize,
                };
                if matches!(
                    t,
                    FieldType::Primitive(Primitive::U8 | Primitive::Byte | Primitive::Char)
                ) {
                    Value::Bytes(c.take(n).map_err(|e| format!("field {}: {e}", f.name))?)
                } else {
                    // Guard against absurd lengths before allocating: every element takes at
                    // least one byte or one value of the budget.
                    if n > c.remaining().max(c.budget) {
                        return Err(format!(
                            "field {}: sequence length {n} exceeds the {} bytes left in the message (and the {} values it may still decode into)",
                            f.name,
                            c.remaining(),
                            c.budget
                        ));
                    }
                    c.spend(n).map_err(|e| format!("field {}: {e}", f.name))?;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(decode_one(defs, t, c, depth)?);
                    }
                    Value::Array(items)
                }
            }
        };
        out.push((f.name.clone(), v));
    }
    Ok(Value::Struct(out))
}

fn decode_one<'a>(
    defs: &MessageDefs,
    t: &FieldType,
    c: &mut Cursor<'a>,
    depth: usize,
) -> Result<Value<'a>, String> {
    use Primitive::*;
    Ok(match t {
        FieldType::Message(m) => decode_struct(defs, m, c, depth + 1)?,
        FieldType::Primitive(p) => match p {
            Bool => Value::Bool(c.read::<1>()?[0] != 0),
            Byte | U8 | Char => Value::UInt(c.read::<1>()?[0] as u64),
            I8 => Value::Int(c.read::<1>()?[0] as i8 as i64),
            I16 => Value::Int(i16::from_le_bytes(c.read()?) as i64),
            U16 => Value::UInt(u16::from_le_bytes(c.read()?) as u64),
            I32 => Value::Int(i32::from_le_bytes(c.read()?) as i64),
            U32 => Value::UInt(u32::from_le_bytes(c.read()?) as u64),
            I64 => Value::Int(i64::from_le_bytes(c.read()?)),
            U64 => Value::UInt(u64::from_le_bytes(c.read()?)),
            F32 => Value::Float(f32::from_le_bytes(c.read()?) as f64),
            F64 => Value::Float(f64::from_le_bytes(c.read()?)),
            String => {
                let n = c.u32()? as usize;
                let b = c.take(n)?;
                let b = b.strip_suffix(&[0]).unwrap_or(b);
                Value::Str(std::string::String::from_utf8_lossy(b).into_owned())
            }
            WString => {
                // wstring: uint32 count of 4-byte characters (rare; kept for completeness).
                let n = c.u32()? as usize;
                let b = c.take(n.saturating_mul(4))?;
                let s: std::string::String = b
                    .chunks_exact(4)
                    .filter_map(|ch| char::from_u32(u32::from_le_bytes(ch.try_into().unwrap())))
                    .take_while(|&ch| ch != '\0')
                    .collect();
                Value::Str(s)
            }
        },
    })
}

#[cfg(test)]
mod tests {
    use super::super::ros2msg;
    use super::*;

    #[test]
    fn decodes_a_header_and_bytes_with_alignment() {
        let defs = ros2msg::parse(
            "test_msgs/msg/T",
            "std_msgs/Header header\nuint8 a\nfloat64 b\nuint8[] data\nint32 K=3\n================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n",
        )
        .unwrap();
        let mut m = vec![0u8, 1, 0, 0];
        m.extend(5i32.to_le_bytes());
        m.extend(7u32.to_le_bytes());
        m.extend(3u32.to_le_bytes());
        m.extend(b"ab\0");
        m.push(9); // a at rel 15
        m.extend([0u8; 0]); // b aligns to 8: rel 16
        m.extend(2.5f64.to_le_bytes());
        m.extend(2u32.to_le_bytes());
        m.extend([1u8, 2]);
        let v = decode(&defs, &m).unwrap();
        assert_eq!(v.path("header.stamp.sec").unwrap().as_f64(), Some(5.0));
        assert_eq!(v.path("header.frame_id").unwrap().as_str(), Some("ab"));
        assert_eq!(v.get("a").unwrap().as_u64(), Some(9));
        assert_eq!(v.get("b").unwrap().as_f64(), Some(2.5));
        assert_eq!(v.get("data").unwrap().as_bytes(), Some(&[1u8, 2][..]));
        // Truncated input is an error, not a panic.
        assert!(decode(&defs, &m[..m.len() - 1]).is_err());
        assert!(decode(&defs, &m[..3]).is_err());
    }

    #[test]
    fn lengths_from_the_definition_are_bounded_by_the_message() {
        // Before: a slice-index panic (pos + n overflowed).
        let defs = ros2msg::parse("t/msg/T", "uint8[18446744073709551615] data\n").unwrap();
        let m = [0u8, 1, 0, 0, 1, 2, 3];
        assert!(decode(&defs, &m).unwrap_err().contains("more were needed"));
        // Before: 10^6 empty structs from 7 bytes (nested deeper: tens of GB).
        let defs = ros2msg::parse(
            "t/msg/T",
            "t/B[1000] b\n================\nMSG: t/B\nt/C[1000] c\n================\nMSG: t/C\n",
        )
        .unwrap();
        let e = decode(&defs, &m).unwrap_err();
        assert!(e.contains("values"), "{e}");
        // A sequence whose length is read from the message, longer than the message.
        let defs = ros2msg::parse("t/msg/T", "float64[] x\n").unwrap();
        let mut m = vec![0u8, 1, 0, 0];
        m.extend(u32::MAX.to_le_bytes());
        assert!(decode(&defs, &m).is_err());
    }

    /// The entry point of fuzz/fuzz_targets/cdr.rs on stable: definitions built from ROS 2's
    /// types (primitives, strings, fixed, bounded and unbounded arrays, nested messages that
    /// repeat) with messages of random bytes, and the same messages truncated. Decoding answers
    /// or errs, never panics, and never returns more values than the bounds allow.
    mod sweep {
        use super::*;
        use proptest::prelude::*;

        const TYPES: [&str; 8] = [
            "uint8", "int32", "float64", "string", "bool", "t/A", "uint16", "wstring",
        ];

        fn field() -> impl Strategy<Value = String> {
            (0..TYPES.len(), 0..5usize, 0..40u64, any::<u64>()).prop_map(|(t, arity, n, big)| {
                let arr = match arity {
                    0 => String::new(),
                    1 => "[]".into(),
                    2 => format!("[{n}]"),
                    3 => format!("[<={n}]"),
                    _ => format!("[{big}]"),
                };
                format!("{}{arr} f", TYPES[t])
            })
        }

        fn definition() -> impl Strategy<Value = String> {
            (
                prop::collection::vec(field(), 1..5),
                prop::collection::vec(field(), 0..4),
            )
                .prop_map(|(root, a)| {
                    let mut s = String::new();
                    for (i, f) in root.iter().enumerate() {
                        s.push_str(&format!("{f}{i}\n"));
                    }
                    s.push_str("================\nMSG: t/A\n");
                    for (i, f) in a.iter().enumerate() {
                        // t/A inside t/A would recurse: the parser must refuse it, not loop.
                        s.push_str(&format!("{}{i}\n", f.replace("t/A", "uint8")));
                    }
                    s
                })
        }

        proptest! {
            #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
            #[test]
            fn decoding_any_bytes_is_an_answer_or_an_error(def in definition(), body in prop::collection::vec(any::<u8>(), 0..256)) {
                let Ok(defs) = ros2msg::parse("t/msg/T", &def) else { return Ok(()) };
                let mut m = vec![0u8, 1, 0, 0];
                m.extend_from_slice(&body);
                let _ = decode(&defs, &m);
                for cut in [0, 1, 4, m.len() / 2] {
                    let _ = decode(&defs, &m[..cut.min(m.len())]);
                }
            }

            #[test]
            fn any_definition_text_parses_or_errs(text in "[a-z0-9_/\\[\\]<=#\n =MSG:]{0,200}", body in prop::collection::vec(any::<u8>(), 0..64)) {
                if let Ok(defs) = ros2msg::parse("t/msg/T", &text) {
                    let _ = decode(&defs, &body);
                }
            }
        }
    }
}
