"""vpd's MCAP logs straight into Polars.

``vpd.read(log)`` decodes every protobuf topic of an MCAP file (any writer's: the schemas come
from the file) in Rust and hands the columns to Polars through Arrow without copying; the tables
are those ``vpd export`` writes: ``log``, ``log_time`` (Datetime ns UTC), then the message's fields,
nested messages flattened into dotted names, repeated fields as lists, enums by name, bytes fields
(images, masks) left out unless ``with_bytes=True``. ``vpd.info(log)`` is ``vpd info --json``;
``vpd.control.LateralCilqr(params).solve(state, speed, curvature)`` the paper's lateral controller;
``vpd.lanes.fit(mask, calibration, transform)`` the lane post-processing of ``vpd infer``.
"""
from __future__ import annotations

import json
import os
from typing import Iterable, Optional, Union

from . import _vpd, control, lanes

__version__ = _vpd.__version__
__all__ = ["read", "read_tables", "info", "control", "lanes", "__version__"]


def _ns(t) -> Optional[int]:
    """A log time in ns: an int, or a datetime (UTC when naive)."""
    if t is None or isinstance(t, int):
        return t
    import datetime as _dt

    if isinstance(t, _dt.datetime):
        if t.tzinfo is None:
            t = t.replace(tzinfo=_dt.timezone.utc)
        d = t - _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
        return (d.days * 86_400 + d.seconds) * 1_000_000_000 + d.microseconds * 1_000
    raise TypeError(f"expected a time in ns (int) or a datetime, got {type(t).__name__}")


def read_tables(log, topics: Union[None, str, Iterable[str]] = None, start=None, end=None, with_bytes: bool = False):
    """The topics of ``log`` as ``vpd._vpd.Table`` objects (Arrow PyCapsule streams: pass one to
    ``polars.DataFrame``, ``pyarrow.table`` or DuckDB)."""
    if isinstance(topics, str):
        topics = [topics]
    elif topics is not None:
        topics = list(topics)
    return _vpd.read(os.fspath(log), topics, _ns(start), _ns(end), with_bytes)


def read(log, topics: Union[None, str, Iterable[str]] = None, start=None, end=None, with_bytes: bool = False):
    """Topics of the MCAP file ``log`` as Polars DataFrames, messages with ``start <= log_time < end``
    (ns or datetime). ``topics`` a string: that topic's DataFrame; a list or None (every protobuf
    topic): a dict of DataFrames by topic."""
    import polars as pl

    tables = read_tables(log, topics, start, end, with_bytes)
    frames = {t.topic: pl.DataFrame(t) for t in tables}
    if isinstance(topics, str):
        return frames[topics]
    return frames


def info(log) -> dict:
    """What ``vpd info --json`` prints for any MCAP file: profile, time range, topics, chunks."""
    return json.loads(_vpd.info_json(os.fspath(log)))
