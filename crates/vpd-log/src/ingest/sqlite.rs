//! rosbag2's sqlite3 storage (`.db3`, the default before ROS 2 Iron), read only: tables
//! `topics(id, name, type, serialization_format, offered_qos_profiles[, type_description_hash])`
//! and `messages(id, topic_id, timestamp, data)`, and since Iron
//! `message_definitions(topic_type, encoding, encoded_message_definition, ...)`.

use crate::{Error, Result};
use rusqlite::{Connection, OpenFlags};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub(crate) struct Topic {
    pub name: String,
    pub type_name: String,
    pub serialization_format: String,
}

/// An open `.db3` bag file.
pub(crate) struct Db3 {
    path: PathBuf,
    conn: Connection,
    /// By topic id.
    pub topics: HashMap<i64, Topic>,
    /// Stored message definitions by type (`sensor_msgs/msg/Image`): (encoding, text).
    pub definitions: HashMap<String, (String, String)>,
}

impl Db3 {
    /// Opens `path` read only and reads its topics (and definitions, where stored). Errors name
    /// the file and say what a rosbag2 sqlite3 file should hold.
    pub fn open(path: &Path) -> Result<Db3> {
        // Read only, and no file is created beside it: an input is never written.
        let conn = Connection::open_with_flags(
            path,
            OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(|e| bad(path, &e))?;
        let tables: Vec<String> = conn
            .prepare("SELECT name FROM sqlite_master WHERE type = 'table'")
            .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
            .map_err(|e| bad(path, &e))?;
        for t in ["topics", "messages"] {
            if !tables.iter().any(|n| n == t) {
                return Err(Error::invalid(
                    path,
                    format!(
                        "SQLite file without a `{t}` table: expected a rosbag2 sqlite3 bag (tables topics and messages; this one has {})",
                        if tables.is_empty() { "none".to_string() } else { tables.join(", ") }
                    ),
                ));
            }
        }
        let topics = conn
            .prepare("SELECT id, name, type, serialization_format FROM topics")
            .and_then(|mut s| {
                s.query_map([], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        Topic {
                            name: r.get(1)?,
                            type_name: r.get(2)?,
                            serialization_format: r.get(3)?,
                        },
                    ))
                })?
                .collect::<rusqlite::Result<HashMap<_, _>>>()
            })
            .map_err(|e| Error::invalid(path, format!("table topics: {e}")))?;
        let mut definitions = HashMap::new();
        if tables.iter().any(|n| n == "message_definitions") {
            definitions = conn
                .prepare("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")
                .and_then(|mut s| {
                    s.query_map([], |r| Ok((r.get::<_, String>(0)?, (r.get(1)?, r.get(2)?))))?
                        .collect::<rusqlite::Result<HashMap<_, _>>>()
                })
                .map_err(|e| Error::invalid(path, format!("table message_definitions: {e}")))?;
        }
        Ok(Db3 {
            path: path.to_path_buf(),
            conn,
            topics,
            definitions,
        })
    }

    pub fn message_count(&self) -> Result<u64> {
        self.conn
            .query_row("SELECT count(*) FROM messages", [], |r| r.get::<_, i64>(0))
            .map(|n| n.max(0) as u64)
            .map_err(|e| Error::invalid(&self.path, format!("table messages: {e}")))
    }

    /// Calls `f(topic_id, timestamp, data)` for every message in timestamp order. A row that is
    /// not (integer, integer >= 0, blob), or a damaged file, is an error naming the row.
    pub fn for_each_message(&self, mut f: impl FnMut(i64, u64, &[u8]) -> Result<()>) -> Result<()> {
        let path = &self.path;
        let mut stmt = self
            .conn
            .prepare("SELECT id, topic_id, timestamp, data FROM messages ORDER BY timestamp, id")
            .map_err(|e| Error::invalid(path, format!("table messages: {e}")))?;
        let mut rows = stmt
            .query([])
            .map_err(|e| Error::invalid(path, format!("table messages: {e}")))?;
        let mut n = 0u64;
        loop {
            let row = match rows.next() {
                Ok(Some(r)) => r,
                Ok(None) => return Ok(()),
                Err(e) => {
                    return Err(Error::invalid(
                        path,
                        format!("table messages, after {n} messages (a damaged or truncated file?): {e}"),
                    ))
                }
            };
            n += 1;
            let id = row.get_ref(0).ok().and_then(|v| v.as_i64().ok()).unwrap_or(-1);
            let field = |e: String| Error::invalid(path, format!("table messages, row id {id}: {e}"));
            let topic_id = row
                .get_ref(1)
                .and_then(|v| Ok(v.as_i64()?))
                .map_err(|e| field(format!("topic_id: {e}")))?;
            let ts = row
                .get_ref(2)
                .and_then(|v| Ok(v.as_i64()?))
                .map_err(|e| field(format!("timestamp: {e}")))?;
            let ts = u64::try_from(ts).map_err(|_| field(format!("timestamp {ts}: expected ns >= 0")))?;
            let data = row
                .get_ref(3)
                .and_then(|v| Ok(v.as_blob()?))
                .map_err(|e| field(format!("data: {e}")))?;
            f(topic_id, ts, data)?;
        }
    }
}

fn bad(path: &Path, e: &rusqlite::Error) -> Error {
    let what = match e.sqlite_error_code() {
        Some(rusqlite::ErrorCode::DatabaseCorrupt) => "a damaged or truncated SQLite file",
        _ => "not a readable SQLite file",
    };
    Error::invalid(
        path,
        format!("{what} ({e}): expected a rosbag2 sqlite3 bag (.db3)"),
    )
}
