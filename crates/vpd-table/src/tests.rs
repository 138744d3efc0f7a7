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
