//! ROS 2 message definitions (`ros2msg` schema encoding, as rosbag2 and rosbags write them into
//! MCAP): the root type's fields, then each dependency after a `====` line and `MSG: pkg/Name`.

use std::collections::HashMap;

#[derive(Debug, Clone, PartialEq)]
pub enum Primitive {
    Bool,
    Byte,
    Char,
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
    String,
    WString,
}

impl Primitive {
    fn parse(s: &str) -> Option<Self> {
        use Primitive::*;
        Some(match s {
            "bool" => Bool,
            "byte" => Byte,
            "char" => Char,
            "int8" => I8,
            "uint8" => U8,
            "int16" => I16,
            "uint16" => U16,
            "int32" => I32,
            "uint32" => U32,
            "int64" => I64,
            "uint64" => U64,
            "float32" => F32,
            "float64" => F64,
            "string" => String,
            "wstring" => WString,
            _ => return None,
        })
    }

    /// Size and CDR alignment in bytes (0 for strings).
    pub fn size(&self) -> usize {
        use Primitive::*;
        match self {
            Bool | Byte | Char | I8 | U8 => 1,
            I16 | U16 => 2,
            I32 | U32 | F32 => 4,
            I64 | U64 | F64 => 8,
            String | WString => 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum FieldType {
    Primitive(Primitive),
    /// A nested message, by normalised name `pkg/Name`.
    Message(String),
}

#[derive(Debug, Clone, PartialEq)]
pub enum Arity {
    Single,
    /// `T[N]`: exactly N elements, no length prefix.
    Fixed(usize),
    /// `T[]` or `T[<=N]`: a uint32 length prefix.
    Sequence,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    pub name: String,
    pub ty: FieldType,
    pub arity: Arity,
}

/// All message types of one schema, by normalised name.
#[derive(Debug, Clone, Default)]
pub struct MessageDefs {
    pub root: String,
    pub types: HashMap<String, Vec<Field>>,
}

/// `sensor_msgs/msg/Image` -> `sensor_msgs/Image`.
pub fn normalise(name: &str) -> String {
    let parts: Vec<&str> = name.split('/').collect();
    match parts.as_slice() {
        [pkg, "msg", n] => format!("{pkg}/{n}"),
        _ => name.to_string(),
    }
}

/// Parses a `ros2msg` schema for `root_name`. Errors name the line (1-based, within the schema).
pub fn parse(root_name: &str, text: &str) -> Result<MessageDefs, String> {
    let root = normalise(root_name);
    let mut defs = MessageDefs {
        root: root.clone(),
        types: HashMap::new(),
    };
    let mut current = root.clone();
    let mut fields = Vec::new();
    let pkg_of = |n: &str| n.split('/').next().unwrap_or("").to_string();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        if line.starts_with("===") {
            defs.types
                .insert(std::mem::take(&mut current), std::mem::take(&mut fields));
            continue;
        }
        if let Some(name) = line.strip_prefix("MSG:") {
            current = normalise(name.trim());
            continue;
        }
        let mut it = line.split_whitespace();
        let (Some(ty), Some(name)) = (it.next(), it.next()) else {
            return Err(format!("line {}: expected `type name`, found `{line}`", i + 1));
        };
        // Constants (`int32 FOO=1`) carry no data.
        if name.contains('=') || it.next().is_some_and(|t| t.starts_with('=')) {
            continue;
        }
        let (base, arity) = match ty.find('[') {
            Some(p) => {
                let inner = ty[p + 1..].trim_end_matches(']');
                let arity = if inner.is_empty() || inner.starts_with("<=") {
                    Arity::Sequence
                } else {
                    Arity::Fixed(
                        inner
                            .parse()
                            .map_err(|_| format!("line {}: bad array size in `{ty}`", i + 1))?,
                    )
                };
                (&ty[..p], arity)
            }
            None => (ty, Arity::Single),
        };
        // Bounded strings (`string<=10`) are strings.
        let base = base.split("<=").next().unwrap_or(base);
        let ty = match Primitive::parse(base) {
            Some(p) => FieldType::Primitive(p),
            None if base == "Header" => FieldType::Message("std_msgs/Header".into()),
            None if base.contains('/') => FieldType::Message(normalise(base)),
            None => FieldType::Message(format!("{}/{base}", pkg_of(&current))),
        };
        fields.push(Field {
            name: name.to_string(),
            ty,
            arity,
        });
    }
    defs.types.insert(current, fields);
    // Every referenced type must be defined.
    for (t, fs) in &defs.types {
        for f in fs {
            if let FieldType::Message(m) = &f.ty {
                if !defs.types.contains_key(m) {
                    return Err(format!(
                        "type {t} field {}: definition of {m} missing from the schema",
                        f.name
                    ));
                }
            }
        }
    }
    Ok(defs)
}
