"""The Python side of the benchmarks against vpd: a protobuf message flattened into a row the way a
user's loop over `mcap` + `mcap-protobuf-support` would (nested messages as dotted names, repeated
fields as lists, enums by name, Timestamps as ns, bytes left out). Shared by export_python.py and
read_python.py so that both compare against the same loop."""
from google.protobuf.descriptor import FieldDescriptor as FD

ONE_COLUMN = {"google.protobuf.Timestamp", "google.protobuf.Duration"}


def value(v, fd):
    if fd.type == FD.TYPE_ENUM:
        ev = fd.enum_type.values_by_number.get(v)
        return ev.name if ev is not None else str(v)
    if fd.type == FD.TYPE_MESSAGE:
        if fd.message_type.full_name in ONE_COLUMN:
            return v.seconds * 1_000_000_000 + v.nanos
        return {f.name: field(v, f) for f in fd.message_type.fields if f.type != FD.TYPE_BYTES}
    return v


def field(m, fd):
    if fd.is_repeated:
        return [value(x, fd) for x in getattr(m, fd.name)]
    if fd.has_presence and not m.HasField(fd.name):
        return None
    return value(getattr(m, fd.name), fd)


def flatten(m, desc, prefix, row):
    for fd in desc.fields:
        if fd.type == FD.TYPE_BYTES:
            continue
        name = prefix + fd.name
        if fd.type == FD.TYPE_MESSAGE and not fd.is_repeated and fd.message_type.full_name not in ONE_COLUMN:
            flatten(getattr(m, fd.name) if m is not None and m.HasField(fd.name) else None, fd.message_type, name + ".", row)
        else:
            row[name] = None if m is None else field(m, fd)
