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

const SEP: &str = "================================================================================\n";
const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

/// vpd's copies of the definitions of the types it ingests (ROS 2 Humble's sensor_msgs and
/// ros-perception's radar_msgs), in the `ros2msg` form rosbag2 stores in MCAP: for bags that store
/// none (`.db3` before Iron). None for any other type.
pub fn builtin(type_name: &str) -> Option<String> {
    let (root, extra) = match normalise(type_name).as_str() {
        "sensor_msgs/Image" => (
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
            "",
        ),
        "sensor_msgs/CompressedImage" => ("std_msgs/Header header\nstring format\nuint8[] data\n", ""),
        "sensor_msgs/CameraInfo" => (
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
            "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
        ),
        "radar_msgs/RadarScan" => (
            "std_msgs/Header header\nradar_msgs/RadarReturn[] returns\n",
            "MSG: radar_msgs/RadarReturn\nfloat32 range\nfloat32 azimuth\nfloat32 elevation\nfloat32 doppler_velocity\nfloat32 amplitude\n",
        ),
        _ => return None,
    };
    let mut s = format!("{root}{SEP}{HEADER}{SEP}{TIME}");
    if !extra.is_empty() {
        s.push_str(SEP);
        s.push_str(extra);
    }
    Some(s)
}

#[cfg(test)]
mod builtin_tests {
    use super::*;

    #[test]
    fn builtin_definitions_parse() {
        for t in [
            "sensor_msgs/msg/Image",
            "sensor_msgs/msg/CompressedImage",
            "sensor_msgs/msg/CameraInfo",
            "radar_msgs/msg/RadarScan",
        ] {
            let text = builtin(t).unwrap();
            let d = parse(t, &text).unwrap_or_else(|e| panic!("{t}: {e}"));
            assert_eq!(d.root, normalise(t));
        }
        assert!(builtin("std_msgs/msg/String").is_none());
    }
}
