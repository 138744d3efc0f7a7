"""`vpd export` (issue 21): the Parquet tables it writes hold, in Polars, pyarrow and DuckDB, the same
rows and values as decoding the log with Python `mcap` + protobuf, over every topic of the sample
log, of a log from another writer (Python's, with maps, oneofs, optional and recursive fields, and
the well-known types), and of the external MCAP files with protobuf schemas.

The expected table is built here from the decoded messages by the layout `vpd export --help`
documents: `log`, `log_time`, then the fields; singular messages flattened into dotted names (null
when unset), repeated fields as lists (messages as structs), maps as sorted {key, value} lists,
enums by name (an unnamed number as its digits), Timestamp/Duration as ns, wrappers as values,
bytes left out, a message that contains itself left out."""
import math
import pathlib
import shutil

import duckdb
import polars as pl
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf import duration_pb2, timestamp_pb2, wrappers_pb2  # noqa: F401 (in the default pool)
from google.protobuf.descriptor import FieldDescriptor as FD
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

TIME_TYPES = {"google.protobuf.Timestamp", "google.protobuf.Duration"}
WRAPPERS = {f"google.protobuf.{n}Value" for n in ("Double", "Float", "Int64", "UInt64", "Int32", "UInt32", "Bool", "String", "Bytes")}


def is_map(fd):
    return fd.type == FD.TYPE_MESSAGE and fd.message_type.GetOptions().map_entry


def is_repeated(fd):
    return fd.is_repeated


def one_column(fd):
    """A message field that is one column rather than flattened."""
    return fd.message_type.full_name in TIME_TYPES or fd.message_type.full_name in WRAPPERS


def value(v, fd, stack):
    """One value of `fd` (not a list) as vpd export writes it; KEEP_OUT when it has no column."""
    if fd.type == FD.TYPE_BYTES:
        return KEEP_OUT
    if fd.type == FD.TYPE_ENUM:
        ev = fd.enum_type.values_by_number.get(v)
        return ev.name if ev is not None else str(v)
    if fd.type == FD.TYPE_MESSAGE:
        name = fd.message_type.full_name
        if name in TIME_TYPES:
            return v.seconds * 1_000_000_000 + v.nanos
        if name in WRAPPERS:
            return value(v.value, fd.message_type.fields_by_name["value"], stack)
        if name in stack:
            return KEEP_OUT
        out = {}
        for f in fd.message_type.fields:
            x = field(v, f, stack + [name])
            if x is not KEEP_OUT:
                out[f.name] = x
        return out if out else KEEP_OUT
    return v


KEEP_OUT = object()


def field(msg, fd, stack):
    if is_map(fd):
        kf, vf = fd.message_type.fields_by_name["key"], fd.message_type.fields_by_name["value"]
        if value_kept(vf, stack) is KEEP_OUT:
            return KEEP_OUT
        m = getattr(msg, fd.name)
        return [{"key": k, "value": value(m[k], vf, stack)} for k in sorted(m)]
    if is_repeated(fd):
        if value_kept(fd, stack) is KEEP_OUT:
            return KEEP_OUT
        return [value(x, fd, stack) for x in getattr(msg, fd.name)]
    if value_kept(fd, stack) is KEEP_OUT:
        return KEEP_OUT
    if fd.has_presence and not msg.HasField(fd.name):
        return None
    return value(getattr(msg, fd.name), fd, stack)


def value_kept(fd, stack):
    """KEEP_OUT when values of `fd` have no column (from the schema alone)."""
    if fd.type == FD.TYPE_BYTES:
        return KEEP_OUT
    if fd.type == FD.TYPE_MESSAGE and not one_column(fd) and not is_map(fd):
        name = fd.message_type.full_name
        if name in stack:
            return KEEP_OUT
        if all(value_kept(f, stack + [name]) is KEEP_OUT for f in fd.message_type.fields):
            return KEEP_OUT
    return None


def flatten(msg, desc, prefix, row, stack):
    for fd in desc.fields:
        name = prefix + fd.name
        if fd.type == FD.TYPE_MESSAGE and not is_repeated(fd) and not one_column(fd):
            sub_name = fd.message_type.full_name
            if sub_name in stack:
                continue
            sub = getattr(msg, fd.name) if msg is not None and msg.HasField(fd.name) else None
            flatten(sub, fd.message_type, name + ".", row, stack + [sub_name])
            continue
        if value_kept(fd, stack) is KEEP_OUT:
            continue
        while name in row:  # a field named like `log` or `log_time`
            name += "_"
        row[name] = None if msg is None else field(msg, fd, stack)


def expected_tables(log, name, start=None, end=None):
    """Per topic: (column names, rows) from Python `mcap` + protobuf."""
    tables = {}
    with open(log, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages(starting_at=start, ending_before=end, log_time_order=True):
            if schema is None or schema.encoding != "protobuf":
                continue
            row = {"log": name, "log_time": message.log_time}
            flatten(msg, msg.DESCRIPTOR, "", row, [msg.DESCRIPTOR.full_name])
            cols, rows = tables.setdefault(channel.topic, (list(row), []))
            rows.append(row)
    return tables


def no_time(dt):
    """The dtype with every Datetime or Duration replaced by Int64 (ns), at any depth."""
    if isinstance(dt, (pl.Datetime, pl.Duration)):
        return pl.Int64
    if isinstance(dt, pl.List):
        return pl.List(no_time(dt.inner))
    if isinstance(dt, pl.Struct):
        return pl.Struct([pl.Field(f.name, no_time(f.dtype)) for f in dt.fields])
    return dt


def pa_no_time(t):
    if pa.types.is_timestamp(t) or pa.types.is_duration(t):
        return pa.int64()
    if pa.types.is_list(t):
        return pa.list_(pa.field(t.value_field.name, pa_no_time(t.value_type), t.value_field.nullable))
    if pa.types.is_struct(t):
        return pa.struct([pa.field(f.name, pa_no_time(f.type), f.nullable) for f in t])
    return t


def polars_rows(df):
    assert df.schema["log_time"] == pl.Datetime("ns", "UTC")
    return df.cast({c: no_time(t) for c, t in df.schema.items()}).to_dicts()


def pyarrow_rows(table):
    schema = pa.schema([pa.field(f.name, pa_no_time(f.type), f.nullable) for f in table.schema])
    return table.cast(schema).to_pylist()


def same(a, b):
    """Equal values, NaN equal to NaN, at any depth."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


def assert_rows(got, want, what):
    assert len(got) == len(want), f"{what}: {len(got)} rows, expected {len(want)}"
    for i, (g, w) in enumerate(zip(got, want)):
        assert same(g, w), f"{what}: row {i} differs:\n got  {g}\n want {w}"


def duckdb_table(path, hive=False):
    """What DuckDB reads from a Parquet file (or a Hive folder), as Arrow."""
    src = f"{path}/**/*.parquet" if hive else str(path)
    return duckdb.connect().sql("SELECT * FROM read_parquet(?, hive_partitioning = ?)", params=[src, hive]).to_arrow_table()


def check_export(vpd, log, tmp_path, extra=()):
    """Exports every topic of `log` and compares each file with the Python decoding."""
    out = tmp_path / (pathlib.Path(log).stem + "-out")
    vpd("export", log, "-o", out, *extra)
    want = expected_tables(log, pathlib.Path(log).stem)
    assert want, f"{log}: no protobuf topic"
    files = sorted(p.name for p in out.iterdir())
    assert len(files) == len(want), f"one file per topic: {files} for {sorted(want)}"
    for topic, (cols, rows) in want.items():
        path = out / (topic.lstrip("/").replace("/", ".") + ".parquet")
        assert path.is_file(), f"{topic}: {path} missing (files: {files})"
        df = pl.read_parquet(path)
        assert df.columns == cols, f"{topic}: columns {df.columns}, expected {cols}"
        assert_rows(polars_rows(df), rows, f"{topic} (Polars)")
        assert_rows(pyarrow_rows(pq.read_table(path)), rows, f"{topic} (pyarrow)")
        t = duckdb_table(path)
        assert t.column_names == cols, f"{topic}: DuckDB columns {t.column_names}"
        assert_rows(pyarrow_rows(t), rows, f"{topic} (DuckDB)")
    return out, want


def test_every_topic_of_the_sample_log(vpd, root, tmp_path):
    out, want = check_export(vpd, root / "sample_logs" / "sample.mcap", tmp_path)
    assert len(want) == 8
    df = pl.read_parquet(out / "radar.front.parquet")
    assert df.schema["targets"].inner.fields, "repeated messages are lists of structs"


def test_with_bytes_keeps_image_data(vpd, root, tmp_path):
    log = root / "sample_logs" / "sample.mcap"
    out = tmp_path / "b"
    vpd("export", log, "--topic", "/camera/front", "--with-bytes", "-o", out)
    df = pl.read_parquet(out / "camera.front.parquet")
    with open(log, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        data = [m.data for _, _, _, m in reader.iter_decoded_messages(topics=["/camera/front"], log_time_order=True)]
    assert df["data"].to_list() == data
    assert df["data"].dtype == pl.Binary
    assert [p.name for p in out.iterdir()] == ["camera.front.parquet"]


def test_time_range(vpd, root, tmp_path):
    log = root / "sample_logs" / "sample.mcap"
    # The sample starts at vpd synth's epoch, 2024-01-01T00:00:00Z; --start/--end count seconds from there, as in
    # vpd filter, and the older --start-ns/--end-ns take log times.
    t0 = 1_704_067_200_000_000_000
    start, end = t0 + 1_000_000_000, t0 + 2_500_000_000
    want = expected_tables(log, "sample", start, end)
    for i, flags in enumerate([["--start-ns", start, "--end-ns", end], ["--start", "1", "--end", "2.5"]]):
        vpd("export", log, "--topic", "/ego/state", "--topic", "/ground_truth/state", *flags, "-o", tmp_path / f"r{i}")
        for topic in ("/ego/state", "/ground_truth/state"):
            path = tmp_path / f"r{i}" / (topic.lstrip("/").replace("/", ".") + ".parquet")
            rows = want[topic][1]
            assert len(rows) == 30
            assert_rows(polars_rows(pl.read_parquet(path)), rows, topic)


def test_several_logs_are_hive_partitioned(vpd, root, tmp_path):
    logs = []
    for name in ("drive-a", "drive b"):
        p = tmp_path / f"{name}.mcap"
        shutil.copyfile(root / "sample_logs" / "sample.mcap", p)
        logs.append(p)
    out = tmp_path / "hive"
    vpd("export", *logs, "-o", out)
    topics = sorted(p.name for p in out.iterdir())
    assert len(topics) == 8 and all(t.startswith("topic=") for t in topics), topics
    assert sorted(p.name for p in (out / "topic=ego.state").iterdir()) == ["log=drive%20b", "log=drive-a"]
    for topic, (cols, rows) in expected_tables(logs[0], "drive-a").items():
        d = out / ("topic=" + topic.lstrip("/").replace("/", "."))
        want = rows + [{**r, "log": "drive b"} for r in rows]
        df = pl.read_parquet(d, hive_partitioning=True).sort("log", "log_time", maintain_order=True)
        assert df.columns == cols
        assert_rows(polars_rows(df), sorted(want, key=lambda r: r["log"]), f"{topic} (Polars, hive)")
        t = pads.dataset(d, format="parquet", partitioning="hive").to_table()
        got = sorted(pyarrow_rows(t.select(cols)), key=lambda r: r["log"])
        assert_rows(got, sorted(want, key=lambda r: r["log"]), f"{topic} (pyarrow, hive)")
        t = duckdb_table(d, hive=True)
        got = sorted(pyarrow_rows(t.select(cols)), key=lambda r: (r["log"], r["log_time"]))
        assert_rows(got, sorted(want, key=lambda r: (r["log"], r["log_time"])), f"{topic} (DuckDB, hive)")


def other_writers_log(path, n=40):
    """A log from Python's mcap-protobuf writer with a schema vpd does not know: nested, repeated
    and map fields, enums (and a number the enum does not name), proto3 optional, a oneof, the
    well-known types, bytes and a recursive message."""
    f = descriptor_pb2.FileDescriptorProto(
        name="other/sample.proto", package="other", syntax="proto3",
        dependency=["google/protobuf/timestamp.proto", "google/protobuf/duration.proto", "google/protobuf/wrappers.proto"],
    )
    T = descriptor_pb2.FieldDescriptorProto
    opt, rep = T.LABEL_OPTIONAL, T.LABEL_REPEATED
    e = f.enum_type.add(name="Kind")
    for i, n_ in enumerate(["KIND_UNKNOWN", "KIND_A", "KIND_B"]):
        e.value.add(name=n_, number=i)
    p = f.message_type.add(name="Point")
    p.field.add(name="x", number=1, type=T.TYPE_DOUBLE, label=opt)
    p.field.add(name="y", number=2, type=T.TYPE_FLOAT, label=opt)
    tree = f.message_type.add(name="Tree")
    tree.field.add(name="name", number=1, type=T.TYPE_STRING, label=opt)
    tree.field.add(name="children", number=2, type=T.TYPE_MESSAGE, type_name=".other.Tree", label=rep)
    inner = f.message_type.add(name="Inner")
    inner.field.add(name="p", number=1, type=T.TYPE_MESSAGE, type_name=".other.Point", label=opt)
    inner.field.add(name="v", number=2, type=T.TYPE_DOUBLE, label=rep)
    s = f.message_type.add(name="Sample")
    entry = s.nested_type.add(name="CountsEntry")
    entry.options.map_entry = True
    entry.field.add(name="key", number=1, type=T.TYPE_STRING, label=opt)
    entry.field.add(name="value", number=2, type=T.TYPE_INT32, label=opt)
    s.oneof_decl.add(name="choice")
    s.oneof_decl.add(name="_maybe")
    add = s.field.add
    add(name="stamp", number=1, type=T.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp", label=opt)
    add(name="where", number=2, type=T.TYPE_MESSAGE, type_name=".other.Point", label=opt)
    add(name="path", number=3, type=T.TYPE_MESSAGE, type_name=".other.Point", label=rep)
    add(name="counts", number=4, type=T.TYPE_MESSAGE, type_name=".other.Sample.CountsEntry", label=rep)
    add(name="kind", number=5, type=T.TYPE_ENUM, type_name=".other.Kind", label=opt)
    add(name="kinds", number=6, type=T.TYPE_ENUM, type_name=".other.Kind", label=rep)
    add(name="maybe", number=7, type=T.TYPE_INT32, label=opt, oneof_index=1, proto3_optional=True)
    add(name="text", number=8, type=T.TYPE_STRING, label=opt, oneof_index=0)
    add(name="number", number=9, type=T.TYPE_SINT64, label=opt, oneof_index=0)
    add(name="wrapped", number=10, type=T.TYPE_MESSAGE, type_name=".google.protobuf.DoubleValue", label=opt)
    add(name="took", number=11, type=T.TYPE_MESSAGE, type_name=".google.protobuf.Duration", label=opt)
    add(name="blob", number=12, type=T.TYPE_BYTES, label=opt)
    add(name="tree", number=13, type=T.TYPE_MESSAGE, type_name=".other.Tree", label=opt)
    add(name="big", number=14, type=T.TYPE_UINT64, label=opt)
    add(name="f32", number=15, type=T.TYPE_FIXED32, label=opt)
    add(name="flag", number=16, type=T.TYPE_BOOL, label=opt)
    add(name="tags", number=17, type=T.TYPE_STRING, label=rep)
    add(name="deep", number=18, type=T.TYPE_MESSAGE, type_name=".other.Inner", label=opt)
    add(name="log_time", number=19, type=T.TYPE_INT64, label=opt)
    pool = descriptor_pool.Default()
    try:
        pool.FindFileByName(f.name)
    except KeyError:
        pool.Add(f)
    Sample = message_factory.GetMessageClass(pool.FindMessageTypeByName("other.Sample"))
    Point = message_factory.GetMessageClass(pool.FindMessageTypeByName("other.Point"))

    from mcap_protobuf.writer import Writer

    with open(path, "wb") as out:
        w = Writer(out)
        for i in range(n):
            m = Sample()
            if i % 3:
                m.stamp.seconds, m.stamp.nanos = 1_700_000_000 + i, i * 1000
            if i % 4:
                m.where.x, m.where.y = i * 0.5, -i / 3
            for k in range(i % 3):
                m.path.append(Point(x=k, y=k + 0.25))
            for k in range(i % 4):
                m.counts[f"c{(7 * k) % 5}"] = k - i
            m.kind = i % 4  # 3 is no name of Kind
            m.kinds.extend([j % 3 for j in range(i % 3)])
            if i % 2:
                m.maybe = 0 if i % 4 == 1 else i
            if i % 5 == 1:
                m.text = f"t{i}"
            elif i % 5 == 2:
                m.number = -(i << 40)
            if i % 3 == 0:
                m.wrapped.value = i * 1.5
            if i % 2 == 0:
                m.took.seconds, m.took.nanos = -i, -5
            m.blob = bytes([i % 256]) * i
            if i % 2:
                m.tree.name = f"root{i}"
                m.tree.children.add(name="child")
            m.big = (1 << 64) - 1 - i
            m.f32 = i * 7
            m.flag = bool(i % 2)
            m.tags.extend([f"tag{j}" for j in range(i % 3)])
            if i % 3 == 1:
                m.deep.v.extend([0.5, float("nan")])
                if i % 2:
                    m.deep.p.x = float("inf")
            m.log_time = -i
            w.write_message("/other/sample", m, log_time=1000 + i * 10, publish_time=1000 + i * 10)
            w.write_message("/other/points", Point(x=i, y=-i), log_time=1000 + i * 10 + 5, publish_time=0)
        w.finish()


def test_a_log_of_another_writer(vpd, tmp_path):
    log = tmp_path / "other.mcap"
    other_writers_log(log)
    out, want = check_export(vpd, log, tmp_path)
    cols = want["/other/sample"][0]
    for c in ("where.x", "deep.p.x", "deep.v", "tree.name", "counts", "log_time_"):
        assert c in cols, cols
    for c in ("blob", "tree.children"):
        assert c not in cols, cols
    df = pl.read_parquet(out / "other.sample.parquet")
    assert df.schema["stamp"] == pl.Datetime("ns", "UTC") and df.schema["took"] == pl.Duration("ns")
    assert df.schema["kind"] == pl.String and "3" in df["kind"].to_list()
    assert df.schema["big"] == pl.UInt64 and df.schema["f32"] == pl.UInt32
    # An unset singular message gives nulls, a set one its values.
    assert df["where.x"].null_count() == 10


def protobuf_logs(folder):
    logs = []
    for p in sorted(pathlib.Path(folder).rglob("*.mcap")):
        try:
            with open(p, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception:
            continue
        if summary and any(s.encoding == "protobuf" for s in summary.schemas.values()):
            logs.append(p)
    return logs


def test_external_logs_with_protobuf_schemas(vpd, external, tmp_path):
    logs = protobuf_logs(external / "mcap")
    if not logs:
        pytest.skip(f"no MCAP file with a protobuf schema under {external / 'mcap'} (its logs are ROS 1/2 and conformance files)")
    for i, log in enumerate(logs):
        check_export(vpd, log, tmp_path / str(i))
