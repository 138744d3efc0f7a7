use crate::{LeftOutReason, TableOptions, TopicTable};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, TimestampNanosecondType, UInt32Type};
use arrow_array::{Array, RecordBatch};
use arrow_schema::{DataType, TimeUnit};
use prost::Message as _;
use prost_reflect::{DescriptorPool, MessageDescriptor};
use vpd_msgs::vpd::{Box2D, BoxSource, Boxes2D, LaneEstimate, LanePolynomial};

fn vpd_descriptor(name: &str) -> MessageDescriptor {
    DescriptorPool::decode(vpd_msgs::DESCRIPTOR_SET)
        .unwrap()
        .get_message_by_name(name)
        .unwrap()
}

fn col<'a>(b: &'a RecordBatch, name: &str) -> &'a dyn Array {
    b.column_by_name(name)
        .unwrap_or_else(|| panic!("no column {name} in {:?}", b.schema()))
        .as_ref()
}

#[test]
fn nested_messages_are_flattened_and_null_when_unset() {
    let mut t = TopicTable::new(vpd_descriptor("vpd.LaneEstimate"), "run", TableOptions::default());
    let with = LaneEstimate {
        timestamp: Some(vpd_msgs::timestamp(1_500_000_123)),
        valid: true,
        left: Some(LanePolynomial {
            c0: 1.75,
            points: 12,
            ..Default::default()
        }),
        road_type_probs: vec![0.1, 0.8, 0.1],
        estimator: "kalman".into(),
        ..Default::default()
    };
    t.push(50, &with.encode_to_vec()).unwrap();
    t.push(100, &LaneEstimate::default().encode_to_vec()).unwrap();
    let b = t.finish();
    assert_eq!(b.num_rows(), 2);
    let schema = b.schema();
    let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    assert_eq!(
        &names[..5],
        ["log", "log_time", "timestamp", "valid", "heading_rad"]
    );
    assert!(
        names.contains(&"left.c0") && names.contains(&"right.x_max_m"),
        "{names:?}"
    );
    assert_eq!(
        b.schema().field_with_name("log_time").unwrap().data_type(),
        &DataType::Timestamp(TimeUnit::Nanosecond, Some("UTC".into()))
    );
    let ts = col(&b, "timestamp").as_primitive::<TimestampNanosecondType>();
    assert_eq!(ts.value(0), 1_500_000_123);
    assert!(ts.is_null(1), "an unset Timestamp is null");
    let c0 = col(&b, "left.c0").as_primitive::<Float64Type>();
    assert_eq!((c0.value(0), c0.is_null(1)), (1.75, true));
    assert_eq!(col(&b, "left.points").as_primitive::<UInt32Type>().value(0), 12);
    assert!(
        col(&b, "right.c0").is_null(0),
        "unset nested message: null columns"
    );
    // proto3 scalars without presence hold their default, as protobuf readers give them.
    let heading = col(&b, "heading_rad").as_primitive::<Float64Type>();
    assert!(heading.is_valid(1) && heading.value(1) == 0.0);
    let probs = col(&b, "road_type_probs").as_list::<i32>();
    assert_eq!(
        probs.value(0).as_primitive::<Float64Type>().values().to_vec(),
        [0.1, 0.8, 0.1]
    );
    assert_eq!(probs.value(1).len(), 0);
    assert_eq!(col(&b, "estimator").as_string::<i32>().value(0), "kalman");
    assert_eq!(col(&b, "log").as_string::<i32>().value(1), "run");
    // The table starts over after finish.
    assert_eq!((t.rows(), t.finish().num_rows()), (0, 0));
}

#[test]
fn repeated_messages_are_lists_of_structs_with_enum_names() {
    let mut t = TopicTable::new(vpd_descriptor("vpd.Boxes2D"), "run", TableOptions::default());
    let m = Boxes2D {
        boxes: vec![
            Box2D {
                x: 3.0,
                class_name: "car".into(),
                source: BoxSource::Model as i32,
                ..Default::default()
            },
            Box2D {
                source: 42, // a number the enum does not name
                ..Default::default()
            },
        ],
        ..Default::default()
    };
    t.push(0, &m.encode_to_vec()).unwrap();
    let b = t.finish();
    let boxes = col(&b, "boxes").as_list::<i32>();
    let s = boxes.value(0);
    let s = s.as_struct();
    assert_eq!(s.len(), 2);
    assert_eq!(
        s.column_by_name("x")
            .unwrap()
            .as_primitive::<Float64Type>()
            .value(0),
        3.0
    );
    let source = s.column_by_name("source").unwrap().as_string::<i32>();
    assert_eq!((source.value(0), source.value(1)), ("BOX_SOURCE_MODEL", "42"));
}

#[test]
fn bytes_are_left_out_unless_asked() {
    let d = vpd_descriptor("foxglove.CompressedImage");
    let img = vpd_msgs::foxglove::CompressedImage {
        data: vec![1, 2, 3],
        format: "png".into(),
        ..Default::default()
    };
    let t = TopicTable::new(d.clone(), "run", TableOptions::default());
    assert!(t.schema().field_with_name("data").is_err());
    assert_eq!(t.left_out()[0].field, "data");
    assert_eq!(t.left_out()[0].reason, LeftOutReason::Bytes);
    let mut t = TopicTable::new(d, "run", TableOptions { with_bytes: true });
    t.push(0, &img.encode_to_vec()).unwrap();
    let b = t.finish();
    assert_eq!(col(&b, "data").as_binary::<i32>().value(0), [1, 2, 3]);
}

#[test]
fn a_bad_message_is_an_error_that_says_what_was_expected() {
    let mut t = TopicTable::new(vpd_descriptor("vpd.EgoState"), "run", TableOptions::default());
    // Field 2 (a double) with a length-delimited wire type and a length past the end.
    let e = t
        .push(0, &[0x12, 0xff, 0xff, 0xff, 0x0f, 1])
        .unwrap_err()
        .to_string();
    assert!(e.contains("expected a vpd.EgoState message (6 bytes)"), "{e}");
    let e = t.push(u64::MAX, &[]).unwrap_err().to_string();
    assert!(e.contains("log_time 18446744073709551615"), "{e}");
}

/// A schema of another writer's: a message that contains itself, a map, a wrapper, a Duration
/// and a oneof, built as a FileDescriptorSet the way any protobuf MCAP writer stores one.
#[test]
fn recursion_maps_wrappers_and_durations() {
    use prost_types::field_descriptor_proto::{Label, Type};
    use prost_types::{
        DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet, MessageOptions,
    };
    let field =
        |name: &str, number: i32, ty: Type, label: Label, type_name: Option<&str>| FieldDescriptorProto {
            name: Some(name.into()),
            number: Some(number),
            r#type: Some(ty as i32),
            label: Some(label as i32),
            type_name: type_name.map(Into::into),
            ..Default::default()
        };
    let (opt, rep) = (Label::Optional, Label::Repeated);
    let entry = DescriptorProto {
        name: Some("TagsEntry".into()),
        field: vec![
            field("key", 1, Type::String, opt, None),
            field("value", 2, Type::Int32, opt, None),
        ],
        options: Some(MessageOptions {
            map_entry: Some(true),
            ..Default::default()
        }),
        ..Default::default()
    };
    let node = DescriptorProto {
        name: Some("Node".into()),
        field: vec![
            field("name", 1, Type::String, opt, None),
            field("children", 2, Type::Message, rep, Some(".t.Node")),
            field("tags", 3, Type::Message, rep, Some(".t.Node.TagsEntry")),
            field(
                "weight",
                4,
                Type::Message,
                opt,
                Some(".google.protobuf.DoubleValue"),
            ),
            field("age", 5, Type::Message, opt, Some(".google.protobuf.Duration")),
        ],
        nested_type: vec![entry],
        ..Default::default()
    };
    let file = FileDescriptorProto {
        name: Some("t.proto".into()),
        package: Some("t".into()),
        syntax: Some("proto3".into()),
        dependency: vec![
            "google/protobuf/wrappers.proto".into(),
            "google/protobuf/duration.proto".into(),
        ],
        message_type: vec![node],
        ..Default::default()
    };
    let set = FileDescriptorSet { file: vec![file] };
    let mut pool = DescriptorPool::new();
    for wk in ["google/protobuf/wrappers.proto", "google/protobuf/duration.proto"] {
        let proto = DescriptorPool::global().get_file_by_name(wk).unwrap();
        pool.add_file_descriptor_proto(proto.file_descriptor_proto().clone())
            .unwrap();
    }
    pool.add_file_descriptor_set(set).unwrap();
    let d = pool.get_message_by_name("t.Node").unwrap();
    let mut t = TopicTable::new(d, "run", TableOptions::default());
    assert_eq!(t.left_out()[0].field, "children");
    assert_eq!(t.left_out()[0].reason, LeftOutReason::Recursive);
    // name=1 "a"; tags {"z": 1, "b": -2}; weight 2.5; age -1.5 s.
    let mut msg = Vec::new();
    msg.extend([0x0a, 1, b'a']);
    for (k, v) in [("z", 1i32), ("b", -2)] {
        let mut e = vec![0x0a, 1, k.as_bytes()[0], 0x10];
        prost::encoding::encode_varint(v as i64 as u64, &mut e);
        msg.push(0x1a);
        prost::encoding::encode_varint(e.len() as u64, &mut msg);
        msg.extend(e);
    }
    msg.extend([0x22, 9, 0x09]);
    msg.extend(2.5f64.to_le_bytes());
    let mut dur = vec![0x08];
    prost::encoding::encode_varint(-1i64 as u64, &mut dur);
    dur.push(0x10);
    prost::encoding::encode_varint(-500_000_000i64 as u64, &mut dur);
    msg.push(0x2a);
    prost::encoding::encode_varint(dur.len() as u64, &mut msg);
    msg.extend(dur);
    t.push(7, &msg).unwrap();
    t.push(8, &[]).unwrap();
    let b = t.finish();
    let tags = col(&b, "tags").as_list::<i32>();
    let e = tags.value(0);
    let e = e.as_struct();
    let keys = e.column(0).as_string::<i32>();
    assert_eq!(
        (keys.value(0), keys.value(1)),
        ("b", "z"),
        "map entries sorted by key"
    );
    let w = col(&b, "weight").as_primitive::<Float64Type>();
    assert_eq!((w.value(0), w.is_null(1)), (2.5, true));
    let age = col(&b, "age").as_primitive::<arrow_array::types::DurationNanosecondType>();
    assert_eq!(age.value(0), -1_500_000_000);
}

#[test]
fn left_out_bytes_are_skipped_on_the_wire_and_checked() {
    let d = vpd_descriptor("foxglove.CompressedImage");
    let img = vpd_msgs::foxglove::CompressedImage {
        data: vec![7; 1000],
        format: "jpeg".into(),
        frame_id: "cam".into(),
        ..Default::default()
    };
    let mut t = TopicTable::new(d, "run", TableOptions::default());
    let enc = img.encode_to_vec();
    t.push(0, &enc).unwrap();
    let b = t.finish();
    assert_eq!(col(&b, "format").as_string::<i32>().value(0), "jpeg");
    assert_eq!(col(&b, "frame_id").as_string::<i32>().value(0), "cam");
    // Cut inside the image bytes: the skipped field's length runs past the end.
    let e = t.push(0, &enc[..500]).unwrap_err().to_string();
    assert!(
        e.contains("expected a foxglove.CompressedImage message (500 bytes)"),
        "{e}"
    );
}

#[test]
fn topic_file_names_are_plain_and_reversible_enough() {
    use crate::topic_dir_name as n;
    assert_eq!(n("/camera/front"), "camera.front");
    assert_eq!(n("/ground_truth/lane_mask"), "ground_truth.lane_mask");
    // Characters a path or a Hive value would misread are percent-encoded; a leading dot would
    // hide the file from Hive readers.
    assert_eq!(n("/a b=c"), "a%20b%3Dc");
    assert_eq!(n("/.x"), "%2Ex");
    assert_eq!(n("/"), "_");
}

/// Pushes `msgs` through the wire fast path and through DynamicMessage alone: each push must
/// succeed or fail in both, and the tables must be equal. After a failure both start again (a
/// failed push may leave a row half appended).
fn same_as_dynamic(d: &MessageDescriptor, opts: TableOptions, msgs: &[Vec<u8>]) -> (usize, usize, u64) {
    let new = || {
        (
            TopicTable::new(d.clone(), "run", opts),
            TopicTable::new(d.clone(), "run", opts).slow_only(),
        )
    };
    let (mut fast, mut slow) = new();
    let (mut ok, mut failed, mut fast_total) = (0, 0, 0);
    let mut good: Vec<&Vec<u8>> = Vec::new();
    for (i, m) in msgs.iter().enumerate() {
        let (a, b) = (fast.push(i as u64, m), slow.push(i as u64, m));
        match (&a, &b) {
            (Ok(()), Ok(())) => {
                ok += 1;
                good.push(m);
            }
            (Err(x), Err(y)) => {
                assert_eq!(x.0, y.0, "message {i} of {}", d.full_name());
                failed += 1;
                // The tables again with the messages since the last failure that decoded, compared.
                fast_total += fast.fast_count();
                (fast, slow) = new();
                for g in good.drain(..) {
                    fast.push(0, g).unwrap();
                    slow.push(0, g).unwrap();
                }
                assert_eq!(
                    fast.finish(),
                    slow.finish(),
                    "{} before message {i}",
                    d.full_name()
                );
            }
            _ => panic!(
                "message {i} of {} ({m:02x?}): fast {a:?}, DynamicMessage {b:?}",
                d.full_name()
            ),
        }
    }
    assert_eq!(fast.finish(), slow.finish(), "{}", d.full_name());
    (ok, failed, fast_total + fast.fast_count())
}

/// A deterministic xorshift, for mutations.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Valid messages and mutations of them (bytes flipped, set to wire-type-changing values,
/// removed, inserted, the message cut or doubled: protobuf merges a message given twice).
fn mutations(valid: &[Vec<u8>], seed: u64, n: usize) -> Vec<Vec<u8>> {
    let mut rng = Rng(seed);
    let mut out: Vec<Vec<u8>> = valid.to_vec();
    for _ in 0..n {
        let mut m = valid[rng.below(valid.len())].clone();
        for _ in 0..1 + rng.below(3) {
            let at = rng.below(m.len());
            match rng.below(6) {
                0 if !m.is_empty() => m[at] ^= 1 << rng.below(8),
                1 if !m.is_empty() => m[at] = [0x00, 0x02, 0x05, 0x0b, 0x80, 0xff][rng.below(6)],
                2 if !m.is_empty() => {
                    m.remove(at);
                }
                3 => m.insert(at, rng.next() as u8),
                4 => m.truncate(at),
                _ => {
                    let copy = m.clone();
                    m.extend(copy);
                }
            }
        }
        out.push(m);
    }
    out
}

#[test]
fn the_wire_path_decodes_every_sample_topic_as_dynamic_message_does() {
    let log = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../sample_logs/sample.mcap");
    let r = vpd_log::LogReader::open(&log).unwrap();
    let mut by_topic: std::collections::BTreeMap<String, (MessageDescriptor, Vec<Vec<u8>>)> =
        Default::default();
    for m in r.messages(&Default::default()).unwrap() {
        let e = by_topic
            .entry(m.channel.topic.clone())
            .or_insert_with(|| (crate::descriptor(&m.channel).unwrap(), Vec::new()));
        e.1.push(m.data);
    }
    assert_eq!(by_topic.len(), 8);
    for (topic, (d, msgs)) in &by_topic {
        // Images: a few, mutations of those are enough.
        let msgs: Vec<Vec<u8>> = msgs
            .iter()
            .take(if d.full_name().contains("Image") { 5 } else { 400 })
            .cloned()
            .collect();
        for with_bytes in [false, true] {
            let opts = TableOptions { with_bytes };
            let (ok, _, fast) = same_as_dynamic(d, opts, &msgs);
            assert_eq!(ok, msgs.len(), "{topic}: every message of the log decodes");
            assert_eq!(
                fast, ok as u64,
                "{topic}: every message of the log takes the wire path"
            );
            let (ok, failed, _) = same_as_dynamic(d, opts, &mutations(&msgs, 0x9e37_79b9_7f4a_7c15, 2000));
            assert!(ok > 0 && failed > 0, "{topic}: {ok} decoded, {failed} failed");
        }
    }
}

/// Every scalar kind singular, repeated (packed and not) and optional, a oneof, nested and
/// repeated messages, an enum, a Timestamp, a wrapper and a map; proto3 and proto2 (with
/// declared defaults): the wire path against DynamicMessage on random messages and mutations.
#[test]
fn the_wire_path_agrees_with_dynamic_message_on_every_field_kind() {
    use prost_reflect::{DynamicMessage, Value};
    use prost_types::field_descriptor_proto::{Label, Type};
    use prost_types::{
        DescriptorProto, EnumDescriptorProto, EnumValueDescriptorProto, FieldDescriptorProto, FieldOptions,
        FileDescriptorProto, FileDescriptorSet, MessageOptions, OneofDescriptorProto,
    };
    let scalars = [
        Type::Double,
        Type::Float,
        Type::Int32,
        Type::Int64,
        Type::Uint32,
        Type::Uint64,
        Type::Sint32,
        Type::Sint64,
        Type::Fixed32,
        Type::Fixed64,
        Type::Sfixed32,
        Type::Sfixed64,
        Type::Bool,
        Type::String,
        Type::Bytes,
    ];
    let file = |syntax: &str, package: &str| {
        let f = |name: String, number: i32, ty: Type, label: Label, type_name: Option<String>| {
            FieldDescriptorProto {
                name: Some(name),
                number: Some(number),
                r#type: Some(ty as i32),
                label: Some(label as i32),
                type_name,
                ..Default::default()
            }
        };
        let mut fields = Vec::new();
        let mut n = 1;
        for (i, ty) in scalars.iter().enumerate() {
            let mut one = f(format!("s{i}"), n, *ty, Label::Optional, None);
            if syntax == "proto2" && !matches!(ty, Type::Bytes) {
                one.default_value = Some(match ty {
                    Type::Bool => "true".into(),
                    Type::String => "dflt".into(),
                    Type::Double | Type::Float => "1.5".into(),
                    _ => "7".into(),
                });
            }
            fields.push(one);
            let mut packed = f(format!("p{i}"), n + 1, *ty, Label::Repeated, None);
            packed.options = Some(FieldOptions {
                packed: Some(syntax == "proto3"),
                ..Default::default()
            });
            fields.push(packed);
            n += 2;
        }
        let enum_name = format!(".{package}.Color");
        let inner_name = format!(".{package}.Inner");
        fields.push(f(
            "color".into(),
            100,
            Type::Enum,
            Label::Optional,
            Some(enum_name.clone()),
        ));
        fields.push(f(
            "colors".into(),
            101,
            Type::Enum,
            Label::Repeated,
            Some(enum_name),
        ));
        fields.push(f(
            "inner".into(),
            102,
            Type::Message,
            Label::Optional,
            Some(inner_name.clone()),
        ));
        fields.push(f(
            "inners".into(),
            103,
            Type::Message,
            Label::Repeated,
            Some(inner_name),
        ));
        fields.push(f(
            "stamp".into(),
            104,
            Type::Message,
            Label::Optional,
            Some(".google.protobuf.Timestamp".into()),
        ));
        fields.push(f(
            "wrapped".into(),
            105,
            Type::Message,
            Label::Optional,
            Some(".google.protobuf.StringValue".into()),
        ));
        fields.push(f(
            "counts".into(),
            106,
            Type::Message,
            Label::Repeated,
            Some(format!(".{package}.Outer.CountsEntry")),
        ));
        let mut a = f("one_a".into(), 107, Type::Int32, Label::Optional, None);
        a.oneof_index = Some(0);
        let mut b = f("one_b".into(), 108, Type::String, Label::Optional, None);
        b.oneof_index = Some(0);
        fields.extend([a, b]);
        fields.push(f("big".into(), 5000, Type::Double, Label::Optional, None));
        let entry = DescriptorProto {
            name: Some("CountsEntry".into()),
            field: vec![
                f("key".into(), 1, Type::String, Label::Optional, None),
                f("value".into(), 2, Type::Int32, Label::Optional, None),
            ],
            options: Some(MessageOptions {
                map_entry: Some(true),
                ..Default::default()
            }),
            ..Default::default()
        };
        let outer = DescriptorProto {
            name: Some("Outer".into()),
            field: fields,
            nested_type: vec![entry],
            oneof_decl: vec![OneofDescriptorProto {
                name: Some("choice".into()),
                ..Default::default()
            }],
            ..Default::default()
        };
        let inner = DescriptorProto {
            name: Some("Inner".into()),
            field: vec![
                f("x".into(), 1, Type::Double, Label::Optional, None),
                f("ids".into(), 2, Type::Sint32, Label::Repeated, None),
                f("name".into(), 3, Type::String, Label::Optional, None),
                f(
                    "stamp".into(),
                    4,
                    Type::Message,
                    Label::Optional,
                    Some(".google.protobuf.Timestamp".into()),
                ),
                f("blob".into(), 5, Type::Bytes, Label::Optional, None),
            ],
            ..Default::default()
        };
        let color = EnumDescriptorProto {
            name: Some("Color".into()),
            value: ["RED", "GREEN", "BLUE"]
                .iter()
                .enumerate()
                .map(|(i, n)| EnumValueDescriptorProto {
                    name: Some(format!("{package}_{n}")),
                    number: Some(i as i32),
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        };
        FileDescriptorProto {
            name: Some(format!("{package}.proto")),
            package: Some(package.into()),
            syntax: Some(syntax.into()),
            dependency: vec![
                "google/protobuf/timestamp.proto".into(),
                "google/protobuf/wrappers.proto".into(),
            ],
            message_type: vec![outer, inner],
            enum_type: vec![color],
            ..Default::default()
        }
    };
    let mut pool = DescriptorPool::new();
    for wk in [
        "google/protobuf/timestamp.proto",
        "google/protobuf/wrappers.proto",
    ] {
        let proto = DescriptorPool::global().get_file_by_name(wk).unwrap();
        pool.add_file_descriptor_proto(proto.file_descriptor_proto().clone())
            .unwrap();
    }
    pool.add_file_descriptor_set(FileDescriptorSet {
        file: vec![file("proto3", "p3"), file("proto2", "p2")],
    })
    .unwrap();
    let mut rng = Rng(0x2545_f491_4f6c_dd1d);
    fn value(kind: &prost_reflect::Kind, rng: &mut Rng, depth: usize) -> Value {
        use prost_reflect::Kind as K;
        let r = rng.next();
        match kind {
            K::Double => Value::F64([0.0, -1.25, f64::NAN, f64::INFINITY, 3e300][(r % 5) as usize]),
            K::Float => Value::F32([0.0, 2.5, f32::NAN, -1e30][(r % 4) as usize]),
            K::Int32 | K::Sint32 | K::Sfixed32 => {
                Value::I32([0, -1, i32::MIN, i32::MAX, 77][(r % 5) as usize])
            }
            K::Int64 | K::Sint64 | K::Sfixed64 => {
                Value::I64([0, -1, i64::MIN, i64::MAX, 1 << 40][(r % 5) as usize])
            }
            K::Uint32 | K::Fixed32 => Value::U32([0, 1, u32::MAX][(r % 3) as usize]),
            K::Uint64 | K::Fixed64 => Value::U64([0, 1, u64::MAX][(r % 3) as usize]),
            K::Bool => Value::Bool(r.is_multiple_of(2)),
            K::String => Value::String(["", "a", "ünï", "long string here"][(r % 4) as usize].into()),
            K::Bytes => Value::Bytes(vec![r as u8; (r % 5) as usize].into()),
            K::Enum(_) => Value::EnumNumber((r % 5) as i32 - 1),
            K::Message(m) => Value::Message(message(m, rng, depth + 1)),
        }
    }
    fn message(d: &MessageDescriptor, rng: &mut Rng, depth: usize) -> prost_reflect::DynamicMessage {
        let mut m = DynamicMessage::new(d.clone());
        for f in d.fields() {
            if depth > 2 || rng.below(3) == 0 {
                continue;
            }
            let kind = f.kind();
            if f.is_map() {
                let prost_reflect::Kind::Message(e) = &kind else {
                    unreachable!()
                };
                let mut map = std::collections::HashMap::new();
                for _ in 0..rng.below(4) {
                    let k = ["a", "b", "c"][rng.below(3)];
                    map.insert(
                        prost_reflect::MapKey::String(k.into()),
                        value(&e.map_entry_value_field().kind(), rng, depth),
                    );
                }
                m.set_field(&f, Value::Map(map));
            } else if f.is_list() {
                let n = rng.below(4);
                m.set_field(
                    &f,
                    Value::List((0..n).map(|_| value(&kind, rng, depth)).collect()),
                );
            } else {
                m.set_field(&f, value(&kind, rng, depth));
            }
        }
        m
    }
    use prost::Message as _;
    for name in ["p3.Outer", "p2.Outer"] {
        let d = pool.get_message_by_name(name).unwrap();
        let valid: Vec<Vec<u8>> = (0..300)
            .map(|_| message(&d, &mut rng, 0).encode_to_vec())
            .collect();
        for with_bytes in [false, true] {
            let opts = TableOptions { with_bytes };
            // Some fail in both: a Timestamp past what ns since 1970 hold.
            let (ok, _, fast) = same_as_dynamic(&d, opts, &valid);
            assert!(ok > 100, "{name}: {ok} of {} decoded", valid.len());
            // The rest hold a map, or both members of the oneof.
            assert!(fast > 30, "{name}: {fast} of {ok} through the wire path");
            let (ok, failed, _) = same_as_dynamic(&d, opts, &mutations(&valid, 0x1234_5678_9abc_def1, 3000));
            assert!(ok > 100 && failed > 100, "{name}: {ok} decoded, {failed} failed");
        }
    }
}

/// `read` goes chunk by chunk; a topic out of log-time order in the file (here /b, written going
/// back in time, across chunks) sends the read through the indexed reader, which sorts it, and
/// rows come out in log-time order either way, each topic whole.
#[test]
fn reads_are_in_log_time_order_when_the_file_is_not() {
    use arrow_array::types::TimestampNanosecondType;
    use vpd_msgs::vpd::EgoState;
    let dir = tempfile::tempdir().unwrap();
    for (name, b_backwards, compress) in [
        ("ordered", false, true),
        ("backwards", true, true),
        ("plain", true, false),
    ] {
        let path = dir.path().join(format!("{name}.mcap"));
        let mut w = vpd_log::LogWriter::with_options(
            &path,
            vpd_log::WriterOptions {
                chunk_size: 2048,
                compress,
                ..Default::default()
            },
        )
        .unwrap();
        for i in 0..500u64 {
            let msg = EgoState {
                speed_mps: i as f64,
                ..Default::default()
            };
            w.write("/a", 1_000 + i * 10, &msg).unwrap();
            let tb = if b_backwards {
                10_000 - i * 10
            } else {
                1_000 + i * 10
            };
            w.write("/b", tb, &msg).unwrap();
        }
        w.finish().unwrap();
        let r = vpd_log::LogReader::open(&path).unwrap();
        assert!(
            r.summary().unwrap().chunk_indexes.len() > 10,
            "{name}: several chunks"
        );
        for (topics, start) in [(vec![], None), (vec!["/b".to_string()], Some(3_000))] {
            let opts = crate::ExportOptions {
                topics: topics.clone(),
                start,
                ..Default::default()
            };
            let out = crate::read(&path, &opts).unwrap();
            assert_eq!(out.len(), if topics.is_empty() { 2 } else { 1 });
            for t in out {
                let times: Vec<i64> = t
                    .batches
                    .iter()
                    .flat_map(|b| {
                        col(b, "log_time")
                            .as_primitive::<TimestampNanosecondType>()
                            .values()
                            .to_vec()
                    })
                    .collect();
                let tb = |i: u64| {
                    if b_backwards {
                        10_000 - i * 10
                    } else {
                        1_000 + i * 10
                    }
                };
                let want = (0..500u64).filter(|&i| start.is_none_or(|s| tb(i) >= s)).count();
                assert_eq!(times.len(), want, "{name} {}", t.topic);
                assert!(
                    times.windows(2).all(|w| w[0] <= w[1]),
                    "{name} {}: in log-time order",
                    t.topic
                );
            }
        }
    }
}
