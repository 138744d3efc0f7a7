//! The label store: one SQLite file (WAL) with images, boxes and the history of every change.
//!
//! Every edit is one `BEGIN IMMEDIATE` transaction that writes the new state and a history row
//! with the state before and after, so two writers (two browser tabs, a server and a CLI import)
//! serialise on SQLite's lock and no edit is lost, and a killed process loses nothing it reported
//! as saved.
//!
//! Boxes that came from ground truth or the model are never edited in place: an edit forks them
//! into a person's box and retires the original (`deleted`, `replaced_by`), so what the model said
//! stays available for evaluation. Accepting a frame merges boxes of one object (same class, IoU
//! above [`MERGE_IOU`]): the reviewed or ground-truth box stays, the other is retired with
//! `merged_into` naming it.

use crate::{Error, Result};
use rusqlite::{params, Connection, OptionalExtension, Row, TransactionBehavior};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Who produced a box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    GroundTruth,
    Model,
    Person,
}

impl Source {
    pub fn as_str(self) -> &'static str {
        match self {
            Source::GroundTruth => "ground-truth",
            Source::Model => "model",
            Source::Person => "person",
        }
    }
    pub fn parse(s: &str) -> Option<Source> {
        match s {
            "ground-truth" => Some(Source::GroundTruth),
            "model" => Some(Source::Model),
            "person" => Some(Source::Person),
            _ => None,
        }
    }
    pub fn to_msg(self) -> vpd_msgs::vpd::BoxSource {
        use vpd_msgs::vpd::BoxSource as B;
        match self {
            Source::GroundTruth => B::GroundTruth,
            Source::Model => B::Model,
            Source::Person => B::Person,
        }
    }
}

/// An image: a frame of an MCAP log (`log`, `topic`, `log_time`) or, when `topic` is empty, an
/// image file at `log` (from imported annotations).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub id: i64,
    pub log: String,
    pub topic: String,
    pub log_time: u64,
    pub sha256: String,
    pub width: u32,
    pub height: u32,
    /// Size of the encoded image, bytes.
    pub bytes: u64,
    /// `png` or `jpeg` (what the log or file holds).
    pub format: String,
    /// A person accepted the frame (all its boxes, or that it has none).
    pub reviewed: bool,
}

/// A box in pixels, origin at the image's top-left corner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelBox {
    pub id: i64,
    pub image_id: i64,
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    pub class_id: u32,
    pub class_name: String,
    pub source: Source,
    pub score: f64,
    pub model_sha256: String,
    pub track_id: u32,
    pub reviewed: bool,
    pub deleted: bool,
    pub replaced_by: Option<i64>,
    /// Topic or file the box was imported from ("" when drawn in the page).
    pub origin: String,
    pub created_at: String,
    pub updated_at: String,
    /// The object is partly hidden by another (VOC `occluded`, CVAT `occluded`).
    #[serde(default)]
    pub occluded: bool,
    /// The object extends past the image border (VOC `truncated`).
    #[serde(default)]
    pub truncated: bool,
    /// Retired on a frame's accept as a duplicate of this box (one object, two sources).
    #[serde(default)]
    pub merged_into: Option<i64>,
}

/// A box to add.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NewBox {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    #[serde(default)]
    pub class_id: Option<u32>,
    pub class_name: String,
    #[serde(default = "person")]
    pub source: Source,
    #[serde(default = "one")]
    pub score: f64,
    #[serde(default)]
    pub model_sha256: String,
    #[serde(default)]
    pub track_id: u32,
    #[serde(default)]
    pub reviewed: bool,
    #[serde(default)]
    pub origin: String,
    #[serde(default)]
    pub occluded: bool,
    #[serde(default)]
    pub truncated: bool,
}

fn person() -> Source {
    Source::Person
}
fn one() -> f64 {
    1.0
}

/// A change of geometry or class; `None` keeps the field.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BoxPatch {
    pub x: Option<f64>,
    pub y: Option<f64>,
    pub w: Option<f64>,
    pub h: Option<f64>,
    pub class_name: Option<String>,
    pub class_id: Option<u32>,
    pub occluded: Option<bool>,
    pub truncated: Option<bool>,
}

/// One row of the history.
#[derive(Debug, Clone, Serialize)]
pub struct Change {
    pub id: i64,
    pub batch: i64,
    pub entity: String,
    pub entity_id: i64,
    pub action: String,
    pub before: Option<serde_json::Value>,
    pub after: Option<serde_json::Value>,
    pub actor: String,
    pub at: String,
    pub undone: bool,
}

/// Which images to list.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImageFilter {
    #[default]
    All,
    Unreviewed,
    /// Has an active model box scoring below the threshold.
    LowScore,
    /// Ground truth and the model disagree (a box of one without a match of IoU >= 0.5 in the
    /// other, same class).
    Disagree,
}

impl ImageFilter {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "" | "all" => Some(Self::All),
            "unreviewed" => Some(Self::Unreviewed),
            "low-score" => Some(Self::LowScore),
            "disagree" => Some(Self::Disagree),
            _ => None,
        }
    }
}

/// Which boxes form a set (for export, evaluation, anchors, writeback).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoxSet {
    /// Active boxes a person reviewed: the labels.
    Reviewed,
    /// Every active box.
    Active,
    /// Everything a source produced, including boxes later deleted or replaced by a person
    /// (the model's original predictions). For `person`: the active person boxes.
    Source(Source),
}

impl BoxSet {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "reviewed" => Some(Self::Reviewed),
            "active" | "all" => Some(Self::Active),
            // A person's truth is what a person reviewed, whoever drew the box first.
            other => Source::parse(other).map(Self::Source),
        }
    }
    fn sql(self) -> &'static str {
        match self {
            BoxSet::Reviewed => "deleted = 0 AND reviewed = 1",
            BoxSet::Active => "deleted = 0",
            BoxSet::Source(Source::Person) => "deleted = 0 AND source = 'person'",
            BoxSet::Source(Source::Model) => "source = 'model'",
            BoxSet::Source(Source::GroundTruth) => "source = 'ground-truth'",
        }
    }
}

/// Progress of the review.
#[derive(Debug, Clone, Serialize, Default, PartialEq)]
pub struct Progress {
    pub images: u64,
    pub reviewed_images: u64,
    pub active_boxes: u64,
    pub reviewed_boxes: u64,
}

const SCHEMA: &str = r#"
CREATE TABLE IF NOT EXISTS images (
    id        INTEGER PRIMARY KEY,
    log       TEXT NOT NULL,
    topic     TEXT NOT NULL,
    log_time  INTEGER NOT NULL,
    sha256    TEXT NOT NULL,
    width     INTEGER NOT NULL,
    height    INTEGER NOT NULL,
    bytes     INTEGER NOT NULL,
    format    TEXT NOT NULL,
    reviewed  INTEGER NOT NULL DEFAULT 0,
    UNIQUE (log, topic, log_time)
);
CREATE INDEX IF NOT EXISTS images_sha256 ON images (sha256);
CREATE TABLE IF NOT EXISTS boxes (
    id           INTEGER PRIMARY KEY,
    image_id     INTEGER NOT NULL REFERENCES images (id),
    x            REAL NOT NULL,
    y            REAL NOT NULL,
    w            REAL NOT NULL,
    h            REAL NOT NULL,
    class_id     INTEGER NOT NULL,
    class_name   TEXT NOT NULL,
    source       TEXT NOT NULL CHECK (source IN ('ground-truth', 'model', 'person')),
    score        REAL NOT NULL,
    model_sha256 TEXT NOT NULL DEFAULT '',
    track_id     INTEGER NOT NULL DEFAULT 0,
    reviewed     INTEGER NOT NULL DEFAULT 0,
    deleted      INTEGER NOT NULL DEFAULT 0,
    replaced_by  INTEGER REFERENCES boxes (id),
    origin       TEXT NOT NULL DEFAULT '',
    created_at   TEXT NOT NULL,
    updated_at   TEXT NOT NULL,
    occluded     INTEGER NOT NULL DEFAULT 0,
    truncated    INTEGER NOT NULL DEFAULT 0,
    merged_into  INTEGER REFERENCES boxes (id)
);
CREATE INDEX IF NOT EXISTS boxes_image ON boxes (image_id);
CREATE TABLE IF NOT EXISTS history (
    id        INTEGER PRIMARY KEY,
    batch     INTEGER NOT NULL,
    entity    TEXT NOT NULL,
    entity_id INTEGER NOT NULL,
    image_id  INTEGER NOT NULL,
    action    TEXT NOT NULL,
    before    TEXT,
    after     TEXT,
    actor     TEXT NOT NULL,
    at        TEXT NOT NULL,
    undone    INTEGER NOT NULL DEFAULT 0,
    undoes    INTEGER
);
CREATE INDEX IF NOT EXISTS history_image ON history (image_id, batch);
"#;

/// Version of the tables below, kept in SQLite's user_version. 2 added boxes.occluded, truncated
/// and merged_into, and history.undoes (the batch an undo undid, for redo); a version 1 store
/// gains them (defaults 0 and NULL) when opened.
const SCHEMA_VERSION: i64 = 2;
/// Columns added after version 1: table, column and its definition for ALTER TABLE.
const ADDED_COLUMNS: &[(&str, &str, &str)] = &[
    ("boxes", "occluded", "INTEGER NOT NULL DEFAULT 0"),
    ("boxes", "truncated", "INTEGER NOT NULL DEFAULT 0"),
    ("boxes", "merged_into", "INTEGER REFERENCES boxes (id)"),
    ("history", "undoes", "INTEGER"),
];
/// Two boxes of one class overlapping by more than this are one object when a frame is accepted.
pub const MERGE_IOU: f64 = 0.5;
const NOW: &str = "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')";
const BOX_COLS: &str = "id, image_id, x, y, w, h, class_id, class_name, source, score, model_sha256, \
     track_id, reviewed, deleted, replaced_by, origin, created_at, updated_at, occluded, truncated, merged_into";
const IMAGE_COLS: &str = "id, log, topic, log_time, sha256, width, height, bytes, format, reviewed";

/// A connection to a label store.
pub struct Store {
    conn: Connection,
    path: PathBuf,
}

impl Store {
    /// Opens the store at `path`, creating it (and its tables) when `create` is set.
    pub fn open(path: impl AsRef<Path>, create: bool) -> Result<Store> {
        let path = path.as_ref().to_path_buf();
        if !create && !path.exists() {
            return Err(Error::NotFound(format!(
                "label store {} does not exist (vpd label import creates one)",
                path.display()
            )));
        }
        let sql = |e| Error::Sql {
            path: path.clone(),
            source: e,
        };
        let conn = Connection::open(&path).map_err(sql)?;
        // Concurrent writers wait for the lock instead of failing.
        conn.busy_timeout(Duration::from_secs(30)).map_err(sql)?;
        let mode: String = conn
            .query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))
            .map_err(sql)?;
        if !mode.eq_ignore_ascii_case("wal") {
            tracing::warn!("{}: journal mode is {mode}, not WAL", path.display());
        }
        // FULL: a committed edit survives power loss too, not only a killed process.
        conn.execute_batch("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON;")
            .map_err(sql)?;
        let version: i64 = conn
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .map_err(sql)?;
        if version > SCHEMA_VERSION {
            return Err(Error::Usage(format!(
                "label store {}: schema version {version}, newer than this vpd's {SCHEMA_VERSION}",
                path.display()
            )));
        }
        conn.execute_batch(SCHEMA).map_err(sql)?;
        if version < SCHEMA_VERSION {
            migrate(&conn).map_err(sql)?;
        }
        Ok(Store { conn, path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn sql(&self, e: rusqlite::Error) -> Error {
        Error::Sql {
            path: self.path.clone(),
            source: e,
        }
    }

    /// Runs `f` in one immediate transaction, with a fresh history batch number.
    fn edit<T>(&mut self, f: impl FnOnce(&Tx) -> Result<T>) -> Result<T> {
        let path = self.path.clone();
        let sql = |e| Error::Sql {
            path: path.clone(),
            source: e,
        };
        let tx = self
            .conn
            .transaction_with_behavior(TransactionBehavior::Immediate)
            .map_err(sql)?;
        let batch: i64 = tx
            .query_row("SELECT COALESCE(MAX(batch), 0) + 1 FROM history", [], |r| {
                r.get(0)
            })
            .map_err(sql)?;
        let t = Tx {
            tx: &tx,
            batch,
            path: &path,
        };
        let out = f(&t)?;
        tx.commit().map_err(sql)?;
        Ok(out)
    }

    // ---- images ----

    /// Adds an image, or returns the id of the one already stored for (log, topic, log_time).
    pub fn add_image(&mut self, img: &Image) -> Result<(i64, bool)> {
        self.edit(|t| t.add_image(img))
    }

    /// Runs several additions in one transaction (an import is one edit).
    pub fn batch<T>(&mut self, f: impl FnOnce(&Tx) -> Result<T>) -> Result<T> {
        self.edit(f)
    }

    pub fn image(&self, id: i64) -> Result<Image> {
        self.conn
            .query_row(
                &format!("SELECT {IMAGE_COLS} FROM images WHERE id = ?1"),
                [id],
                image_row,
            )
            .optional()
            .map_err(|e| self.sql(e))?
            .ok_or_else(|| Error::NotFound(format!("no image {id} in {}", self.path.display())))
    }

    pub fn images(&self) -> Result<Vec<Image>> {
        let mut st = self
            .conn
            .prepare(&format!(
                "SELECT {IMAGE_COLS} FROM images ORDER BY log, topic, log_time, id"
            ))
            .map_err(|e| self.sql(e))?;
        let rows = st.query_map([], image_row).map_err(|e| self.sql(e))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| self.sql(e))
    }

    pub fn images_by_sha256(&self, sha: &str) -> Result<Vec<Image>> {
        let mut st = self
            .conn
            .prepare(&format!(
                "SELECT {IMAGE_COLS} FROM images WHERE sha256 = ?1 ORDER BY id"
            ))
            .map_err(|e| self.sql(e))?;
        let rows = st.query_map([sha], image_row).map_err(|e| self.sql(e))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| self.sql(e))
    }

    /// Images passing `filter`, in review order. `low_score` is the threshold of
    /// [`ImageFilter::LowScore`].
    pub fn filtered_images(&self, filter: ImageFilter, low_score: f64) -> Result<Vec<Image>> {
        let all = self.images()?;
        Ok(match filter {
            ImageFilter::All => all,
            ImageFilter::Unreviewed => all.into_iter().filter(|i| !i.reviewed).collect(),
            ImageFilter::LowScore => {
                let mut keep = Vec::new();
                for i in all {
                    let n: i64 = self
                        .conn
                        .query_row(
                            "SELECT COUNT(*) FROM boxes WHERE image_id = ?1 AND deleted = 0 \
                             AND source = 'model' AND score < ?2",
                            params![i.id, low_score],
                            |r| r.get(0),
                        )
                        .map_err(|e| self.sql(e))?;
                    if n > 0 {
                        keep.push(i);
                    }
                }
                keep
            }
            ImageFilter::Disagree => {
                let mut keep = Vec::new();
                for i in all {
                    let b = self.boxes(i.id)?;
                    let gt: Vec<&LabelBox> = b.iter().filter(|b| b.source == Source::GroundTruth).collect();
                    let md: Vec<&LabelBox> = b.iter().filter(|b| b.source == Source::Model).collect();
                    let unmatched = |a: &[&LabelBox], o: &[&LabelBox]| {
                        a.iter()
                            .any(|x| !o.iter().any(|y| y.class_name == x.class_name && iou(x, y) >= 0.5))
                    };
                    if unmatched(&gt, &md) || unmatched(&md, &gt) {
                        keep.push(i);
                    }
                }
                keep
            }
        })
    }

    /// Marks the image reviewed and every active box on it accepted.
    ///
    /// Boxes of one object are merged first ([`merge_plan`]): the reviewed or ground-truth box is
    /// kept and accepted, the duplicate is retired (`deleted`, `merged_into`) so it is not a label,
    /// and a model box stays among the model's predictions for evaluation. One undo reverts all.
    pub fn accept_image(&mut self, image_id: i64, actor: &str) -> Result<Image> {
        self.image(image_id)?;
        self.edit(|t| {
            let before = t.image(image_id)?;
            let active = t.boxes_where("image_id = ?1 AND deleted = 0", params![image_id])?;
            for (dup, keep) in merge_plan(&active) {
                let cur = t.box_(dup)?;
                let mut m = cur.clone();
                m.deleted = true;
                m.merged_into = Some(keep);
                t.write_box(&m)?;
                t.history(
                    "box",
                    dup,
                    image_id,
                    "merge",
                    Some(&cur),
                    Some(&t.box_(dup)?),
                    actor,
                )?;
            }
            let boxes = t.boxes_where(
                "image_id = ?1 AND deleted = 0 AND reviewed = 0",
                params![image_id],
            )?;
            for b in boxes {
                let mut a = b.clone();
                a.reviewed = true;
                t.write_box(&a)?;
                t.history(
                    "box",
                    b.id,
                    image_id,
                    "accept",
                    Some(&b),
                    Some(&t.box_(b.id)?),
                    actor,
                )?;
            }
            t.exec("UPDATE images SET reviewed = 1 WHERE id = ?1", params![image_id])?;
            let after = t.image(image_id)?;
            t.history(
                "image",
                image_id,
                image_id,
                "accept",
                Some(&before),
                Some(&after),
                actor,
            )?;
            Ok(after)
        })
    }

    // ---- boxes ----

    pub fn boxes(&self, image_id: i64) -> Result<Vec<LabelBox>> {
        self.boxes_where("image_id = ?1 AND deleted = 0", params![image_id])
    }

    /// Every box of `set`, ordered by image then id.
    pub fn box_set(&self, set: BoxSet) -> Result<Vec<LabelBox>> {
        self.boxes_where(set.sql(), [])
    }

    /// Every box, deleted ones too.
    pub fn all_boxes(&self) -> Result<Vec<LabelBox>> {
        self.boxes_where("1", [])
    }

    fn boxes_where(&self, cond: &str, p: impl rusqlite::Params) -> Result<Vec<LabelBox>> {
        let mut st = self
            .conn
            .prepare(&format!(
                "SELECT {BOX_COLS} FROM boxes WHERE {cond} ORDER BY image_id, id"
            ))
            .map_err(|e| self.sql(e))?;
        let rows = st.query_map(p, box_row).map_err(|e| self.sql(e))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| self.sql(e))
    }

    pub fn get_box(&self, id: i64) -> Result<LabelBox> {
        self.conn
            .query_row(
                &format!("SELECT {BOX_COLS} FROM boxes WHERE id = ?1"),
                [id],
                box_row,
            )
            .optional()
            .map_err(|e| self.sql(e))?
            .ok_or_else(|| Error::NotFound(format!("no box {id} in {}", self.path.display())))
    }

    /// Adds a box to an image.
    pub fn add_box(&mut self, image_id: i64, b: &NewBox, actor: &str) -> Result<LabelBox> {
        self.image(image_id)?;
        self.edit(|t| {
            if let Some(c) = b.class_id {
                t.check_class(c, &b.class_name)?;
            }
            t.add_box(image_id, b, actor)
        })
    }

    /// Changes a box's geometry or class. A ground-truth or model box is forked into a reviewed
    /// person box; a person's box is changed in place. Returns the box as it now is.
    pub fn update_box(&mut self, id: i64, p: &BoxPatch, actor: &str) -> Result<LabelBox> {
        self.get_box(id)?;
        check_patch(p)?;
        // Read inside the transaction: a concurrent edit of another field must not be undone.
        self.edit(|t| {
            let cur = t.box_(id)?;
            if cur.deleted {
                return Err(Error::NotFound(format!("box {id} was deleted")));
            }
            let (class_id, class_name) = match (&p.class_name, p.class_id) {
                (Some(n), Some(c)) => {
                    t.check_class(c, n)?;
                    (c, n.clone())
                }
                (None, Some(c)) if c != cur.class_id => (c, t.class_name_of(c)?),
                (Some(n), None) if *n != cur.class_name => (t.class_id_for(n)?, n.clone()),
                _ => (cur.class_id, cur.class_name.clone()),
            };
            let mut n = cur.clone();
            n.x = p.x.unwrap_or(cur.x);
            n.y = p.y.unwrap_or(cur.y);
            n.w = p.w.unwrap_or(cur.w);
            n.h = p.h.unwrap_or(cur.h);
            n.class_name = class_name;
            n.class_id = class_id;
            n.occluded = p.occluded.unwrap_or(cur.occluded);
            n.truncated = p.truncated.unwrap_or(cur.truncated);
            if cur.source == Source::Person {
                n.reviewed = true;
                t.write_box(&n)?;
                t.history(
                    "box",
                    id,
                    cur.image_id,
                    "update",
                    Some(&cur),
                    Some(&t.box_(id)?),
                    actor,
                )?;
                t.box_(id)
            } else {
                let nb = NewBox {
                    x: n.x,
                    y: n.y,
                    w: n.w,
                    h: n.h,
                    class_id: Some(n.class_id),
                    class_name: n.class_name.clone(),
                    source: Source::Person,
                    score: 1.0,
                    model_sha256: String::new(),
                    track_id: cur.track_id,
                    reviewed: true,
                    origin: String::new(),
                    occluded: n.occluded,
                    truncated: n.truncated,
                };
                let created = t.add_box(cur.image_id, &nb, actor)?;
                let mut old = cur.clone();
                old.deleted = true;
                old.replaced_by = Some(created.id);
                t.write_box(&old)?;
                t.history(
                    "box",
                    id,
                    cur.image_id,
                    "replace",
                    Some(&cur),
                    Some(&t.box_(id)?),
                    actor,
                )?;
                Ok(created)
            }
        })
    }

    pub fn delete_box(&mut self, id: i64, actor: &str) -> Result<()> {
        self.get_box(id)?;
        self.edit(|t| {
            let cur = t.box_(id)?;
            if cur.deleted {
                return Ok(());
            }
            let mut d = cur.clone();
            d.deleted = true;
            t.write_box(&d)?;
            t.history(
                "box",
                id,
                cur.image_id,
                "delete",
                Some(&cur),
                Some(&t.box_(id)?),
                actor,
            )
        })
    }

    pub fn accept_box(&mut self, id: i64, actor: &str) -> Result<LabelBox> {
        self.get_box(id)?;
        self.edit(|t| {
            let cur = t.box_(id)?;
            let mut a = cur.clone();
            a.reviewed = true;
            t.write_box(&a)?;
            let after = t.box_(id)?;
            t.history("box", id, cur.image_id, "accept", Some(&cur), Some(&after), actor)?;
            Ok(after)
        })
    }

    /// Undoes the latest edit not yet undone (on `image_id` when given): restores every row of
    /// its batch to its state before. Imports are not undone. Returns the image id it touched.
    pub fn undo(&mut self, image_id: Option<i64>, actor: &str) -> Result<Option<i64>> {
        self.edit(|t| {
            let cond = if image_id.is_some() { "AND image_id = ?1" } else { "AND ?1 IS NULL" };
            let batch: Option<i64> = t
                .tx
                .query_row(
                    &format!(
                        "SELECT MAX(batch) FROM history WHERE undone = 0 AND action NOT IN ('import', 'undo', 'redo') {cond}"
                    ),
                    params![image_id],
                    |r| r.get(0),
                )
                .map_err(|e| t.sql(e))?;
            let Some(batch) = batch else { return Ok(None) };
            let touched = t.restore_batch(batch, "undo", actor)?;
            t.exec("UPDATE history SET undone = 1 WHERE batch = ?1", params![batch])?;
            t.exec("UPDATE history SET undoes = ?1 WHERE batch = ?2", params![batch, t.batch])?;
            Ok(touched)
        })
    }

    /// Redoes the latest undo (on `image_id` when given) while no edit came after it: restores
    /// every row to its state before that undo, and the undone edit can be undone again. Returns
    /// the image id it touched.
    pub fn redo(&mut self, image_id: Option<i64>, actor: &str) -> Result<Option<i64>> {
        self.edit(|t| {
            let cond = if image_id.is_some() {
                "AND image_id = ?1"
            } else {
                "AND ?1 IS NULL"
            };
            let found: Option<(i64, i64)> =
                t.tx.query_row(
                    &format!(
                        "SELECT batch, undoes FROM history WHERE action = 'undo' AND undone = 0 \
                         AND undoes IS NOT NULL {cond} ORDER BY batch DESC LIMIT 1"
                    ),
                    params![image_id],
                    |r| Ok((r.get(0)?, r.get(1)?)),
                )
                .optional()
                .map_err(|e| t.sql(e))?;
            let Some((ub, orig)) = found else { return Ok(None) };
            // A new edit after the undo ends what can be redone (as in any editor).
            let newer: bool =
                t.tx.query_row(
                    &format!(
                        "SELECT EXISTS (SELECT 1 FROM history WHERE batch > ?2 AND undone = 0 \
                         AND action NOT IN ('import', 'undo', 'redo') {cond})"
                    ),
                    params![image_id, ub],
                    |r| r.get(0),
                )
                .map_err(|e| t.sql(e))?;
            if newer {
                return Ok(None);
            }
            let touched = t.restore_batch(ub, "redo", actor)?;
            t.exec("UPDATE history SET undone = 1 WHERE batch = ?1", params![ub])?;
            t.exec("UPDATE history SET undone = 0 WHERE batch = ?1", params![orig])?;
            Ok(touched)
        })
    }

    /// Fills the frames between box `id` and the nearest earlier keyframe of its track (a reviewed
    /// box of the same track id, same log and topic) with boxes interpolated linearly in log time:
    /// a proposal of the track (a person's unreviewed box) on such a frame is moved, a frame
    /// without one gets one (accept merges it into a ground-truth box of the object). One edit (one
    /// undo). Returns the boxes it placed, in frame order.
    pub fn interpolate(&mut self, id: i64, actor: &str) -> Result<Vec<LabelBox>> {
        let b = self.get_box(id)?;
        if b.track_id == 0 {
            return Err(Error::Usage(format!(
                "box {id} has no track: propagate a box to make one"
            )));
        }
        let im = self.image(b.image_id)?;
        let frames: Vec<(i64, u64)> = {
            let mut st = self
                .conn
                .prepare(
                    "SELECT id, log_time FROM images WHERE log = ?1 AND topic = ?2 AND log_time < ?3 \
                     ORDER BY log_time DESC",
                )
                .map_err(|e| self.sql(e))?;
            let rows = st
                .query_map(params![im.log, im.topic, im.log_time as i64], |r| {
                    Ok((r.get(0)?, r.get::<_, i64>(1)? as u64))
                })
                .map_err(|e| self.sql(e))?;
            rows.collect::<Result<_, _>>().map_err(|e| self.sql(e))?
        };
        let mut between = Vec::new();
        let mut key = None;
        for (fid, t) in frames {
            let on: Vec<LabelBox> = self
                .boxes(fid)?
                .into_iter()
                .filter(|x| x.track_id == b.track_id)
                .collect();
            if let Some(k) = on.iter().find(|x| x.reviewed) {
                key = Some((k.clone(), t));
                break;
            }
            // Only a proposal is moved: ground truth and the model's boxes are never edited.
            let proposal = on.into_iter().find(|x| x.source == Source::Person);
            between.push((fid, t, proposal));
        }
        let Some((k, t0)) = key else {
            return Err(Error::NotFound(format!(
                "track {} has no reviewed box on an earlier frame of {} to interpolate from",
                b.track_id, im.log
            )));
        };
        let t1 = im.log_time;
        self.edit(|t| {
            let mut out = Vec::new();
            for (fid, ft, existing) in between.into_iter().rev() {
                let a = (ft - t0) as f64 / (t1 - t0) as f64;
                let lerp = |p: f64, q: f64| p + (q - p) * a;
                let (x, y, w, h) = (lerp(k.x, b.x), lerp(k.y, b.y), lerp(k.w, b.w), lerp(k.h, b.h));
                match existing {
                    Some(cur) => {
                        let mut n = cur.clone();
                        (n.x, n.y, n.w, n.h) = (x, y, w, h);
                        t.write_box(&n)?;
                        let after = t.box_(cur.id)?;
                        t.history("box", cur.id, fid, "interpolate", Some(&cur), Some(&after), actor)?;
                        out.push(after);
                    }
                    None => {
                        let nb = NewBox {
                            x,
                            y,
                            w,
                            h,
                            class_id: Some(b.class_id),
                            class_name: b.class_name.clone(),
                            source: Source::Person,
                            score: 1.0,
                            model_sha256: String::new(),
                            track_id: b.track_id,
                            reviewed: false,
                            origin: String::new(),
                            occluded: b.occluded,
                            truncated: b.truncated,
                        };
                        out.push(t.add_box(fid, &nb, actor)?);
                    }
                }
            }
            Ok(out)
        })
    }

    /// Copies box `id` onto the next frame of its log and topic (by log time) as a person's
    /// unreviewed box of the same track, for the reviewer to adjust: a simple track. Both boxes get
    /// the track id (a new one when the box had none). Returns the new box.
    pub fn propagate(&mut self, id: i64, actor: &str) -> Result<LabelBox> {
        let b = self.get_box(id)?;
        let im = self.image(b.image_id)?;
        if im.topic.is_empty() {
            return Err(Error::Usage(format!(
                "box {id} is on an image file: it has no next frame"
            )));
        }
        let next: Option<i64> = self
            .conn
            .query_row(
                "SELECT id FROM images WHERE log = ?1 AND topic = ?2 AND log_time > ?3 ORDER BY log_time LIMIT 1",
                params![im.log, im.topic, im.log_time as i64],
                |r| r.get(0),
            )
            .optional()
            .map_err(|e| self.sql(e))?;
        let Some(next) = next else {
            return Err(Error::NotFound(format!(
                "box {id} is on the last frame of its log"
            )));
        };
        self.edit(|t| {
            let cur = t.box_(id)?;
            let track = if cur.track_id != 0 {
                cur.track_id
            } else {
                let n: u32 =
                    t.tx.query_row("SELECT COALESCE(MAX(track_id), 0) + 1 FROM boxes", [], |r| {
                        r.get(0)
                    })
                    .map_err(|e| t.sql(e))?;
                let mut c = cur.clone();
                c.track_id = n;
                t.exec("UPDATE boxes SET track_id = ?1 WHERE id = ?2", params![n, id])?;
                t.history("box", id, cur.image_id, "track", Some(&cur), Some(&c), actor)?;
                n
            };
            let nb = NewBox {
                x: cur.x,
                y: cur.y,
                w: cur.w,
                h: cur.h,
                class_id: Some(cur.class_id),
                class_name: cur.class_name.clone(),
                source: Source::Person,
                score: 1.0,
                model_sha256: String::new(),
                track_id: track,
                reviewed: false,
                origin: String::new(),
                occluded: cur.occluded,
                truncated: cur.truncated,
            };
            t.add_box(next, &nb, actor)
        })
    }

    pub fn history(&self, image_id: Option<i64>) -> Result<Vec<Change>> {
        let mut st = self
            .conn
            .prepare(
                "SELECT id, batch, entity, entity_id, action, before, after, actor, at, undone FROM history \
                 WHERE ?1 IS NULL OR image_id = ?1 ORDER BY id",
            )
            .map_err(|e| self.sql(e))?;
        let rows = st
            .query_map(params![image_id], |r| {
                let j = |s: Option<String>| s.and_then(|s| serde_json::from_str(&s).ok());
                Ok(Change {
                    id: r.get(0)?,
                    batch: r.get(1)?,
                    entity: r.get(2)?,
                    entity_id: r.get(3)?,
                    action: r.get(4)?,
                    before: j(r.get(5)?),
                    after: j(r.get(6)?),
                    actor: r.get(7)?,
                    at: r.get(8)?,
                    undone: r.get(9)?,
                })
            })
            .map_err(|e| self.sql(e))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| self.sql(e))
    }

    /// Class names by id, from every box in the store.
    pub fn classes(&self) -> Result<Vec<(u32, String)>> {
        let mut st = self
            .conn
            .prepare("SELECT DISTINCT class_id, class_name FROM boxes ORDER BY class_id, class_name")
            .map_err(|e| self.sql(e))?;
        let rows = st
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
            .map_err(|e| self.sql(e))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| self.sql(e))
    }

    pub fn progress(&self) -> Result<Progress> {
        let q = |s: &str| -> Result<u64> {
            self.conn
                .query_row(s, [], |r| r.get::<_, i64>(0))
                .map(|v| v as u64)
                .map_err(|e| self.sql(e))
        };
        Ok(Progress {
            images: q("SELECT COUNT(*) FROM images")?,
            reviewed_images: q("SELECT COUNT(*) FROM images WHERE reviewed = 1")?,
            active_boxes: q("SELECT COUNT(*) FROM boxes WHERE deleted = 0")?,
            reviewed_boxes: q("SELECT COUNT(*) FROM boxes WHERE deleted = 0 AND reviewed = 1")?,
        })
    }

    /// The distinct logs the store's images come from (and image files, for file images).
    pub fn sources(&self) -> Result<Vec<String>> {
        let mut st = self
            .conn
            .prepare("SELECT DISTINCT log FROM images ORDER BY log")
            .map_err(|e| self.sql(e))?;
        let rows = st.query_map([], |r| r.get(0)).map_err(|e| self.sql(e))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| self.sql(e))
    }
}

/// Brings an older store to [`SCHEMA_VERSION`] in one transaction: the tables exist (SCHEMA ran),
/// so only the columns added since are missing.
fn migrate(conn: &Connection) -> rusqlite::Result<()> {
    conn.execute_batch("BEGIN IMMEDIATE")?;
    let run = || -> rusqlite::Result<()> {
        for (table, col, def) in ADDED_COLUMNS {
            let have: bool = conn.query_row(
                &format!("SELECT EXISTS (SELECT 1 FROM pragma_table_info('{table}') WHERE name = ?1)"),
                [col],
                |r| r.get(0),
            )?;
            if !have {
                conn.execute_batch(&format!("ALTER TABLE {table} ADD COLUMN {col} {def}"))?;
            }
        }
        conn.execute_batch(&format!("PRAGMA user_version = {SCHEMA_VERSION}"))
    };
    match run() {
        Ok(()) => conn.execute_batch("COMMIT"),
        Err(e) => {
            let _ = conn.execute_batch("ROLLBACK");
            Err(e)
        }
    }
}

fn check_patch(p: &BoxPatch) -> Result<()> {
    for (name, v) in [("x", p.x), ("y", p.y), ("w", p.w), ("h", p.h)] {
        if let Some(v) = v {
            if !v.is_finite() || (matches!(name, "w" | "h") && v <= 0.0) {
                return Err(Error::Usage(format!(
                    "box {name} must be a finite number{}, got {v}",
                    if matches!(name, "w" | "h") { " above 0" } else { "" }
                )));
            }
        }
    }
    Ok(())
}

pub(crate) fn check_new(b: &NewBox) -> Result<()> {
    check_patch(&BoxPatch {
        x: Some(b.x),
        y: Some(b.y),
        w: Some(b.w),
        h: Some(b.h),
        ..Default::default()
    })?;
    if b.class_name.is_empty() {
        return Err(Error::Usage("a box needs a class name".into()));
    }
    Ok(())
}

/// Which boxes of one image are duplicates of another, as (duplicate, kept) pairs: same class, IoU
/// above [`MERGE_IOU`]. The kept box is the first in the order reviewed, then ground truth, then
/// model or proposal (by score); only unreviewed boxes are retired, and two reviewed or two ground-truth boxes
/// are never merged with each other: a person or the world said they are two objects.
pub fn merge_plan(boxes: &[LabelBox]) -> Vec<(i64, i64)> {
    // An unreviewed person's box is a proposal (propagated from another frame), as the model's.
    let rank = |b: &LabelBox| match (b.reviewed, b.source) {
        (true, _) => 0,
        (false, Source::GroundTruth) => 1,
        (false, Source::Model | Source::Person) => 2,
    };
    let mut order: Vec<&LabelBox> = boxes.iter().filter(|b| !b.deleted).collect();
    order.sort_by(|a, b| {
        rank(a)
            .cmp(&rank(b))
            .then(b.score.total_cmp(&a.score))
            .then(a.id.cmp(&b.id))
    });
    let mut gone = std::collections::HashSet::new();
    let mut plan = Vec::new();
    for (i, k) in order.iter().enumerate() {
        if gone.contains(&k.id) {
            continue;
        }
        for d in &order[i + 1..] {
            let (rk, rd) = (rank(k), rank(d));
            let mergeable = !d.reviewed && (rd > rk || rd == 2);
            if mergeable && !gone.contains(&d.id) && d.class_name == k.class_name && iou(k, d) > MERGE_IOU {
                gone.insert(d.id);
                plan.push((d.id, k.id));
            }
        }
    }
    plan
}

/// IoU of two boxes (continuous coordinates, as pycocotools).
pub fn iou(a: &LabelBox, b: &LabelBox) -> f64 {
    iou_xywh([a.x, a.y, a.w, a.h], [b.x, b.y, b.w, b.h])
}

pub fn iou_xywh(a: [f64; 4], b: [f64; 4]) -> f64 {
    let iw = (a[0] + a[2]).min(b[0] + b[2]) - a[0].max(b[0]);
    let ih = (a[1] + a[3]).min(b[1] + b[3]) - a[1].max(b[1]);
    if iw <= 0.0 || ih <= 0.0 {
        return 0.0;
    }
    let inter = iw * ih;
    let union = a[2] * a[3] + b[2] * b[3] - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}

fn image_row(r: &Row) -> rusqlite::Result<Image> {
    Ok(Image {
        id: r.get(0)?,
        log: r.get(1)?,
        topic: r.get(2)?,
        log_time: r.get::<_, i64>(3)? as u64,
        sha256: r.get(4)?,
        width: r.get(5)?,
        height: r.get(6)?,
        bytes: r.get::<_, i64>(7)? as u64,
        format: r.get(8)?,
        reviewed: r.get(9)?,
    })
}

fn box_row(r: &Row) -> rusqlite::Result<LabelBox> {
    let s: String = r.get(8)?;
    Ok(LabelBox {
        id: r.get(0)?,
        image_id: r.get(1)?,
        x: r.get(2)?,
        y: r.get(3)?,
        w: r.get(4)?,
        h: r.get(5)?,
        class_id: r.get(6)?,
        class_name: r.get(7)?,
        source: Source::parse(&s).ok_or_else(|| {
            rusqlite::Error::FromSqlConversionFailure(
                8,
                rusqlite::types::Type::Text,
                format!("bad source {s}").into(),
            )
        })?,
        score: r.get(9)?,
        model_sha256: r.get(10)?,
        track_id: r.get(11)?,
        reviewed: r.get(12)?,
        deleted: r.get(13)?,
        replaced_by: r.get(14)?,
        origin: r.get(15)?,
        created_at: r.get(16)?,
        updated_at: r.get(17)?,
        occluded: r.get(18)?,
        truncated: r.get(19)?,
        merged_into: r.get(20)?,
    })
}

/// An open edit: one transaction and its history batch.
pub struct Tx<'a> {
    tx: &'a rusqlite::Transaction<'a>,
    batch: i64,
    path: &'a Path,
}

impl Tx<'_> {
    fn sql(&self, e: rusqlite::Error) -> Error {
        Error::Sql {
            path: self.path.to_path_buf(),
            source: e,
        }
    }
    fn exec(&self, s: &str, p: impl rusqlite::Params) -> Result<usize> {
        self.tx.execute(s, p).map_err(|e| self.sql(e))
    }

    /// Puts every row that history batch `batch` changed back to its state before the batch
    /// (newest change first), recording each as `action` ("undo" or "redo"). A box the batch
    /// created is retired: its rows stay, the history refers to them. Returns the image touched.
    fn restore_batch(&self, batch: i64, action: &str, actor: &str) -> Result<Option<i64>> {
        let mut st = self
            .tx
            .prepare("SELECT id, entity, entity_id, image_id, before FROM history WHERE batch = ?1 ORDER BY id DESC")
            .map_err(|e| self.sql(e))?;
        let rows: Vec<(i64, String, i64, i64, Option<String>)> = st
            .query_map([batch], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?))
            })
            .map_err(|e| self.sql(e))?
            .collect::<Result<_, _>>()
            .map_err(|e| self.sql(e))?;
        let mut touched = None;
        for (hid, entity, eid, img, before) in rows {
            touched = Some(img);
            match (entity.as_str(), before) {
                ("box", Some(b)) => {
                    let b: LabelBox = serde_json::from_str(&b).map_err(|e| {
                        Error::invalid(
                            self.path,
                            format!("history row {hid}"),
                            format!("bad box JSON: {e}"),
                        )
                    })?;
                    let now = self.box_(eid)?;
                    self.write_box(&b)?;
                    self.history("box", eid, img, action, Some(&now), Some(&self.box_(eid)?), actor)?;
                }
                ("box", None) => {
                    let now = self.box_(eid)?;
                    let mut d = now.clone();
                    d.deleted = true;
                    self.write_box(&d)?;
                    self.history("box", eid, img, action, Some(&now), Some(&self.box_(eid)?), actor)?;
                }
                ("image", Some(b)) => {
                    let b: Image = serde_json::from_str(&b).map_err(|e| {
                        Error::invalid(
                            self.path,
                            format!("history row {hid}"),
                            format!("bad image JSON: {e}"),
                        )
                    })?;
                    let now = self.image(eid)?;
                    self.exec(
                        "UPDATE images SET reviewed = ?1 WHERE id = ?2",
                        params![b.reviewed, eid],
                    )?;
                    self.history(
                        "image",
                        eid,
                        img,
                        action,
                        Some(&now),
                        Some(&self.image(eid)?),
                        actor,
                    )?;
                }
                _ => {}
            }
        }
        Ok(touched)
    }

    /// Adds an image unless (log, topic, log_time) is stored; returns its id and whether it is new.
    pub fn add_image(&self, img: &Image) -> Result<(i64, bool)> {
        let found: Option<i64> = self
            .tx
            .query_row(
                "SELECT id FROM images WHERE log = ?1 AND topic = ?2 AND log_time = ?3",
                params![img.log, img.topic, img.log_time as i64],
                |r| r.get(0),
            )
            .optional()
            .map_err(|e| self.sql(e))?;
        if let Some(id) = found {
            return Ok((id, false));
        }
        self.exec(
            "INSERT INTO images (log, topic, log_time, sha256, width, height, bytes, format, reviewed) \
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
            params![
                img.log,
                img.topic,
                img.log_time as i64,
                img.sha256,
                img.width,
                img.height,
                img.bytes as i64,
                img.format,
                img.reviewed
            ],
        )?;
        Ok((self.tx.last_insert_rowid(), true))
    }

    pub fn image(&self, id: i64) -> Result<Image> {
        self.tx
            .query_row(
                &format!("SELECT {IMAGE_COLS} FROM images WHERE id = ?1"),
                [id],
                image_row,
            )
            .map_err(|e| self.sql(e))
    }

    pub fn set_image_reviewed(&self, id: i64, reviewed: bool) -> Result<()> {
        self.exec(
            "UPDATE images SET reviewed = ?1 WHERE id = ?2",
            params![reviewed, id],
        )
        .map(|_| ())
    }

    fn box_(&self, id: i64) -> Result<LabelBox> {
        self.tx
            .query_row(
                &format!("SELECT {BOX_COLS} FROM boxes WHERE id = ?1"),
                [id],
                box_row,
            )
            .map_err(|e| self.sql(e))
    }

    fn boxes_where(&self, cond: &str, p: impl rusqlite::Params) -> Result<Vec<LabelBox>> {
        let mut st = self
            .tx
            .prepare(&format!("SELECT {BOX_COLS} FROM boxes WHERE {cond} ORDER BY id"))
            .map_err(|e| self.sql(e))?;
        let rows = st.query_map(p, box_row).map_err(|e| self.sql(e))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| self.sql(e))
    }

    /// Whether the image already holds boxes imported from `origin` as `source`.
    pub fn has_boxes_from(&self, image_id: i64, source: Source, origin: &str) -> Result<bool> {
        self.tx
            .query_row(
                "SELECT EXISTS (SELECT 1 FROM boxes WHERE image_id = ?1 AND source = ?2 AND origin = ?3)",
                params![image_id, source.as_str(), origin],
                |r| r.get(0),
            )
            .map_err(|e| self.sql(e))
    }

    /// Whether the image already holds boxes imported from `origin`, of any source.
    pub fn has_boxes_from_origin(&self, image_id: i64, origin: &str) -> Result<bool> {
        self.tx
            .query_row(
                "SELECT EXISTS (SELECT 1 FROM boxes WHERE image_id = ?1 AND origin = ?2)",
                params![image_id, origin],
                |r| r.get(0),
            )
            .map_err(|e| self.sql(e))
    }

    /// The id of a class name: the one in use, else the next free one.
    pub fn class_id_for(&self, name: &str) -> Result<u32> {
        let found: Option<u32> = self
            .tx
            .query_row(
                "SELECT MIN(class_id) FROM boxes WHERE class_name = ?1",
                [name],
                |r| r.get(0),
            )
            .map_err(|e| self.sql(e))?;
        if let Some(c) = found {
            return Ok(c);
        }
        // The lowest id not in use. Not MAX + 1: a box given id u32::MAX would leave no room
        // above it, and every later new class would fail.
        let free: Option<i64> = self
            .tx
            .query_row(
                "SELECT MIN(c) FROM (SELECT 0 AS c UNION ALL SELECT class_id + 1 FROM boxes) \
                 WHERE c <= 4294967295 AND c NOT IN (SELECT class_id FROM boxes)",
                [],
                |r| r.get(0),
            )
            .map_err(|e| self.sql(e))?;
        free.and_then(|c| u32::try_from(c).ok()).ok_or_else(|| {
            Error::Usage(format!(
                "class {name:?}: every class id 0..=4294967295 is in use in {}",
                self.path.display()
            ))
        })
    }

    /// An id given with a class name must not already name another class.
    pub fn check_class(&self, id: u32, name: &str) -> Result<()> {
        let other: Option<String> = self
            .tx
            .query_row(
                "SELECT class_name FROM boxes WHERE class_id = ?1 AND class_name != ?2 LIMIT 1",
                params![id, name],
                |r| r.get(0),
            )
            .optional()
            .map_err(|e| self.sql(e))?;
        match other {
            Some(o) => Err(Error::Usage(format!(
                "class id {id} is {o:?} in this store, not {name:?}; give another id or none"
            ))),
            None => Ok(()),
        }
    }

    /// The name of a class id in use.
    fn class_name_of(&self, id: u32) -> Result<String> {
        self.tx
            .query_row(
                "SELECT MIN(class_name) FROM boxes WHERE class_id = ?1",
                [id],
                |r| r.get::<_, Option<String>>(0),
            )
            .map_err(|e| self.sql(e))?
            .ok_or_else(|| Error::Usage(format!("class id {id} is not in use: give its class_name too")))
    }

    /// Adds a box (with a history row; action `import` when it has an origin).
    pub fn add_box(&self, image_id: i64, b: &NewBox, actor: &str) -> Result<LabelBox> {
        check_new(b)?;
        let class_id = match b.class_id {
            Some(c) => c,
            None => self.class_id_for(&b.class_name)?,
        };
        self.exec(
            &format!(
                "INSERT INTO boxes (image_id, x, y, w, h, class_id, class_name, source, score, model_sha256, \
                 track_id, reviewed, origin, occluded, truncated, created_at, updated_at) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, {NOW}, {NOW})"
            ),
            params![
                image_id,
                b.x,
                b.y,
                b.w,
                b.h,
                class_id,
                b.class_name,
                b.source.as_str(),
                b.score,
                b.model_sha256,
                b.track_id,
                b.reviewed,
                b.origin,
                b.occluded,
                b.truncated
            ],
        )?;
        let id = self.tx.last_insert_rowid();
        let after = self.box_(id)?;
        let action = if b.origin.is_empty() { "create" } else { "import" };
        self.history(
            "box",
            id,
            image_id,
            action,
            None::<&LabelBox>,
            Some(&after),
            actor,
        )?;
        Ok(after)
    }

    fn write_box(&self, b: &LabelBox) -> Result<()> {
        self.exec(
            &format!(
                "UPDATE boxes SET x = ?2, y = ?3, w = ?4, h = ?5, class_id = ?6, class_name = ?7, reviewed = ?8, \
                 deleted = ?9, replaced_by = ?10, occluded = ?11, truncated = ?12, merged_into = ?13, \
                 track_id = ?14, updated_at = {NOW} WHERE id = ?1"
            ),
            params![
                b.id,
                b.x,
                b.y,
                b.w,
                b.h,
                b.class_id,
                b.class_name,
                b.reviewed,
                b.deleted,
                b.replaced_by,
                b.occluded,
                b.truncated,
                b.merged_into,
                b.track_id
            ],
        )
        .map(|_| ())
    }

    #[allow(clippy::too_many_arguments)]
    fn history<T: Serialize>(
        &self,
        entity: &str,
        entity_id: i64,
        image_id: i64,
        action: &str,
        before: Option<&T>,
        after: Option<&T>,
        actor: &str,
    ) -> Result<()> {
        let j = |v: Option<&T>| v.map(|v| serde_json::to_string(v).expect("plain structs serialise"));
        self.exec(
            &format!(
                "INSERT INTO history (batch, entity, entity_id, image_id, action, before, after, actor, at) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, {NOW})"
            ),
            params![
                self.batch,
                entity,
                entity_id,
                image_id,
                action,
                j(before),
                j(after),
                actor
            ],
        )
        .map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn img(log: &str, t: u64) -> Image {
        Image {
            id: 0,
            log: log.into(),
            topic: "/camera/front".into(),
            log_time: t,
            sha256: format!("{t:064x}"),
            width: 100,
            height: 80,
            bytes: 10,
            format: "png".into(),
            reviewed: false,
        }
    }

    fn nb(x: f64, source: Source) -> NewBox {
        NewBox {
            x,
            y: 5.0,
            w: 10.0,
            h: 20.0,
            class_id: None,
            class_name: "car".into(),
            source,
            score: 0.9,
            model_sha256: String::new(),
            track_id: 0,
            reviewed: false,
            origin: String::new(),
            occluded: false,
            truncated: false,
        }
    }

    #[test]
    fn edits_history_and_undo() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let (im, new) = s.add_image(&img("a.mcap", 1)).unwrap();
        assert!(new);
        assert_eq!(s.add_image(&img("a.mcap", 1)).unwrap(), (im, false));
        let b = s.add_box(im, &nb(1.0, Source::Person), "t").unwrap();
        assert_eq!(b.class_id, 0);
        let moved = s
            .update_box(
                b.id,
                &BoxPatch {
                    x: Some(7.0),
                    ..Default::default()
                },
                "t",
            )
            .unwrap();
        assert_eq!((moved.id, moved.x), (b.id, 7.0));
        assert_eq!(s.undo(Some(im), "t").unwrap(), Some(im));
        assert_eq!(s.get_box(b.id).unwrap().x, 1.0);
        s.delete_box(b.id, "t").unwrap();
        assert!(s.boxes(im).unwrap().is_empty());
        s.undo(None, "t").unwrap();
        assert_eq!(s.boxes(im).unwrap().len(), 1);
        // create, update, delete, their undos
        let h = s.history(Some(im)).unwrap();
        assert_eq!(h.iter().filter(|c| c.action == "undo").count(), 2);
        assert!(h
            .iter()
            .filter(|c| c.action != "undo")
            .all(|c| c.undone || c.action == "create"));
    }

    #[test]
    fn model_boxes_fork_on_edit_and_stay_for_evaluation() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let (im, _) = s.add_image(&img("a.mcap", 1)).unwrap();
        let m = s.add_box(im, &nb(1.0, Source::Model), "t").unwrap();
        let p = s
            .update_box(
                m.id,
                &BoxPatch {
                    w: Some(30.0),
                    class_name: Some("truck".into()),
                    ..Default::default()
                },
                "t",
            )
            .unwrap();
        assert_ne!(p.id, m.id);
        assert_eq!(
            (p.source, p.reviewed, p.w, p.class_id),
            (Source::Person, true, 30.0, 1)
        );
        let old = s.get_box(m.id).unwrap();
        assert!(old.deleted);
        assert_eq!(old.replaced_by, Some(p.id));
        assert_eq!(s.box_set(BoxSet::Source(Source::Model)).unwrap().len(), 1);
        assert_eq!(s.box_set(BoxSet::Reviewed).unwrap(), vec![p.clone()]);
        // One undo reverts the fork as a whole.
        s.undo(Some(im), "t").unwrap();
        let active = s.boxes(im).unwrap();
        assert_eq!(active.len(), 1);
        assert_eq!(active[0].id, m.id);
        assert!(s
            .update_box(
                m.id,
                &BoxPatch {
                    w: Some(-1.0),
                    ..Default::default()
                },
                "t"
            )
            .is_err());
    }

    #[test]
    fn accept_image_and_progress() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let (a, _) = s.add_image(&img("a.mcap", 1)).unwrap();
        let (_b, _) = s.add_image(&img("a.mcap", 2)).unwrap();
        s.add_box(a, &nb(1.0, Source::GroundTruth), "t").unwrap();
        s.add_box(a, &nb(50.0, Source::Model), "t").unwrap();
        assert_eq!(s.filtered_images(ImageFilter::Disagree, 0.5).unwrap().len(), 1);
        assert_eq!(
            s.filtered_images(ImageFilter::LowScore, 0.5).unwrap().len(),
            0,
            "the model box scores 0.9"
        );
        assert_eq!(s.filtered_images(ImageFilter::LowScore, 0.95).unwrap()[0].id, a);
        // Once the model box sits on the ground truth, they agree.
        let m = s
            .boxes(a)
            .unwrap()
            .into_iter()
            .find(|b| b.source == Source::Model)
            .unwrap();
        s.delete_box(m.id, "t").unwrap();
        s.add_box(a, &nb(1.5, Source::Model), "t").unwrap();
        assert!(s.filtered_images(ImageFilter::Disagree, 0.5).unwrap().is_empty());
        s.accept_image(a, "t").unwrap();
        let p = s.progress().unwrap();
        // The model's box of the ground truth's object is merged into it: one label.
        assert_eq!(
            p,
            Progress {
                images: 2,
                reviewed_images: 1,
                active_boxes: 1,
                reviewed_boxes: 1
            }
        );
        assert_eq!(s.filtered_images(ImageFilter::Unreviewed, 0.5).unwrap().len(), 1);
        s.undo(Some(a), "t").unwrap();
        assert_eq!(s.progress().unwrap().reviewed_boxes, 0);
    }

    fn at(x: f64, y: f64, w: f64, h: f64, class: &str, source: Source, score: f64) -> NewBox {
        NewBox {
            y,
            w,
            h,
            class_name: class.into(),
            score,
            ..nb(x, source)
        }
    }

    #[test]
    fn accept_merges_boxes_of_one_object_and_keeps_the_reviewed_one() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let (im, _) = s.add_image(&img("a.mcap", 1)).unwrap();
        let gt = s
            .add_box(
                im,
                &at(10.0, 10.0, 20.0, 20.0, "car", Source::GroundTruth, 1.0),
                "t",
            )
            .unwrap();
        // The model's box of the same car (IoU 0.68), and a second, weaker one (IoU 0.6).
        let m1 = s
            .add_box(im, &at(12.0, 11.0, 20.0, 20.0, "car", Source::Model, 0.9), "t")
            .unwrap();
        let m2 = s
            .add_box(im, &at(8.0, 13.0, 21.0, 19.0, "car", Source::Model, 0.4), "t")
            .unwrap();
        // Same place, another class: another object as far as the labels go.
        let truck = s
            .add_box(im, &at(11.0, 10.0, 20.0, 20.0, "truck", Source::Model, 0.8), "t")
            .unwrap();
        // A model box a person corrected (reviewed) and the ground truth box under it.
        let gt2 = s
            .add_box(
                im,
                &at(60.0, 40.0, 20.0, 30.0, "car", Source::GroundTruth, 1.0),
                "t",
            )
            .unwrap();
        let m3 = s
            .add_box(im, &at(61.0, 41.0, 20.0, 30.0, "car", Source::Model, 0.7), "t")
            .unwrap();
        let fixed = s
            .update_box(
                m3.id,
                &BoxPatch {
                    x: Some(60.5),
                    occluded: Some(true),
                    ..Default::default()
                },
                "t",
            )
            .unwrap();
        // Two ground-truth boxes overlapping are two objects.
        let gt3 = s
            .add_box(
                im,
                &at(0.0, 50.0, 20.0, 20.0, "car", Source::GroundTruth, 1.0),
                "t",
            )
            .unwrap();
        let gt4 = s
            .add_box(
                im,
                &at(2.0, 50.0, 20.0, 20.0, "car", Source::GroundTruth, 1.0),
                "t",
            )
            .unwrap();
        s.accept_image(im, "t").unwrap();
        let kept: Vec<i64> = s.boxes(im).unwrap().iter().map(|b| b.id).collect();
        assert_eq!(kept, vec![gt.id, truck.id, fixed.id, gt3.id, gt4.id]);
        assert!(s.boxes(im).unwrap().iter().all(|b| b.reviewed));
        assert!(s.get_box(fixed.id).unwrap().occluded);
        for (dup, into) in [(m1.id, gt.id), (m2.id, gt.id), (gt2.id, fixed.id)] {
            let b = s.get_box(dup).unwrap();
            assert!(b.deleted && !b.reviewed, "{b:?}");
            assert_eq!(b.merged_into, Some(into));
        }
        // Labels hold one box per object; the model's predictions keep every box it gave.
        let labels = s.box_set(BoxSet::Reviewed).unwrap();
        assert_eq!(labels.len(), 5);
        for (i, a) in labels.iter().enumerate() {
            for b in &labels[i + 1..] {
                let pair = [a.id, b.id];
                if a.class_name == b.class_name && pair != [gt3.id, gt4.id] {
                    assert!(iou(a, b) <= MERGE_IOU, "{a:?} {b:?}");
                }
            }
        }
        assert_eq!(s.box_set(BoxSet::Source(Source::Model)).unwrap().len(), 4);
        let merges = s.history(Some(im)).unwrap();
        assert_eq!(merges.iter().filter(|c| c.action == "merge").count(), 3);
        // One undo reverts the accept and its merges.
        s.undo(Some(im), "t").unwrap();
        assert_eq!(s.boxes(im).unwrap().len(), 8);
        assert!(s.get_box(m1.id).unwrap().merged_into.is_none());
        // Accepting again merges again.
        s.accept_image(im, "t").unwrap();
        assert_eq!(s.boxes(im).unwrap().len(), 5);
    }

    #[test]
    fn redo_after_undo_and_not_after_a_new_edit() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let (im, _) = s.add_image(&img("a.mcap", 1)).unwrap();
        let b = s.add_box(im, &nb(1.0, Source::Person), "t").unwrap();
        let mv = |x| BoxPatch {
            x: Some(x),
            ..Default::default()
        };
        s.update_box(b.id, &mv(2.0), "t").unwrap();
        s.update_box(b.id, &mv(3.0), "t").unwrap();
        assert_eq!(s.redo(Some(im), "t").unwrap(), None, "nothing undone yet");
        s.undo(Some(im), "t").unwrap();
        s.undo(Some(im), "t").unwrap();
        assert_eq!(s.get_box(b.id).unwrap().x, 1.0);
        assert_eq!(s.redo(Some(im), "t").unwrap(), Some(im));
        assert_eq!(s.get_box(b.id).unwrap().x, 2.0);
        assert_eq!(s.redo(Some(im), "t").unwrap(), Some(im));
        assert_eq!(s.get_box(b.id).unwrap().x, 3.0);
        assert_eq!(s.redo(Some(im), "t").unwrap(), None);
        // A redone edit undoes again; a new edit after an undo ends the redo.
        s.undo(Some(im), "t").unwrap();
        assert_eq!(s.get_box(b.id).unwrap().x, 2.0);
        s.update_box(b.id, &mv(9.0), "t").unwrap();
        assert_eq!(s.redo(Some(im), "t").unwrap(), None);
        assert_eq!(s.get_box(b.id).unwrap().x, 9.0);
        // Undo and redo of a frame's accept with its merges.
        let (im2, _) = s.add_image(&img("a.mcap", 2)).unwrap();
        s.add_box(im2, &nb(1.0, Source::GroundTruth), "t").unwrap();
        s.add_box(im2, &nb(1.5, Source::Model), "t").unwrap();
        s.accept_image(im2, "t").unwrap();
        assert_eq!(s.boxes(im2).unwrap().len(), 1);
        s.undo(Some(im2), "t").unwrap();
        assert_eq!(s.boxes(im2).unwrap().len(), 2);
        s.redo(Some(im2), "t").unwrap();
        assert_eq!(s.boxes(im2).unwrap().len(), 1);
        assert!(s.image(im2).unwrap().reviewed);
    }

    #[test]
    fn propagate_copies_a_box_to_the_next_frame_of_its_track() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let (a, _) = s.add_image(&img("a.mcap", 10)).unwrap();
        let (c, _) = s.add_image(&img("a.mcap", 30)).unwrap();
        let (b, _) = s.add_image(&img("a.mcap", 20)).unwrap();
        let (_other, _) = s.add_image(&img("b.mcap", 15)).unwrap();
        let src = s.add_box(a, &nb(4.0, Source::GroundTruth), "t").unwrap();
        let p = s.propagate(src.id, "t").unwrap();
        assert_eq!(p.image_id, b, "the next frame by log time, of the same log");
        assert_eq!(
            (p.x, p.class_name.as_str(), p.source, p.reviewed),
            (4.0, "car", Source::Person, false)
        );
        let track = s.get_box(src.id).unwrap().track_id;
        assert!(track > 0 && p.track_id == track);
        let p2 = s.propagate(p.id, "t").unwrap();
        assert_eq!((p2.image_id, p2.track_id), (c, track));
        assert!(s
            .propagate(p2.id, "t")
            .unwrap_err()
            .to_string()
            .contains("last frame"));
        // On the next frame the model's box of the same object merges into the proposal on accept.
        s.add_box(b, &nb(4.5, Source::Model), "t").unwrap();
        s.accept_image(b, "t").unwrap();
        let kept = s.boxes(b).unwrap();
        assert_eq!(kept.len(), 1);
        assert_eq!((kept[0].id, kept[0].reviewed), (p.id, true));
        // Undo of a propagate removes the copy and gives the box back its track id.
        let (d, _) = s.add_image(&img("c.mcap", 1)).unwrap();
        let (_e, _) = s.add_image(&img("c.mcap", 2)).unwrap();
        let q = s.add_box(d, &nb(1.0, Source::Person), "t").unwrap();
        let copy = s.propagate(q.id, "t").unwrap();
        s.undo(None, "t").unwrap();
        assert!(s.get_box(copy.id).unwrap().deleted);
        assert_eq!(s.get_box(q.id).unwrap().track_id, 0);
    }

    #[test]
    fn interpolate_fills_the_frames_between_two_keyframes() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let ids: Vec<i64> = (0..5)
            .map(|k| s.add_image(&img("a.mcap", 100 + 10 * k)).unwrap().0)
            .collect();
        let k0 = s.add_box(ids[0], &nb(0.0, Source::Person), "t").unwrap();
        let k0 = s.accept_box(k0.id, "t").unwrap();
        // Track: propagate to frame 1, then to 2, 3, 4; move the last one and review it.
        let mut last = k0.clone();
        for _ in 0..4 {
            last = s.propagate(last.id, "t").unwrap();
        }
        assert_eq!(last.image_id, ids[4]);
        let k1 = s
            .update_box(
                last.id,
                &BoxPatch {
                    x: Some(40.0),
                    w: Some(30.0),
                    ..Default::default()
                },
                "t",
            )
            .unwrap();
        assert!(k1.reviewed);
        // Frame 2 has no box of the track (deleted): it gets a new one.
        let on2 = s.boxes(ids[2]).unwrap()[0].clone();
        s.delete_box(on2.id, "t").unwrap();
        let placed = s.interpolate(k1.id, "t").unwrap();
        assert_eq!(
            placed.iter().map(|b| b.image_id).collect::<Vec<_>>(),
            ids[1..4].to_vec()
        );
        for (i, b) in placed.iter().enumerate() {
            let a = (i + 1) as f64 / 4.0;
            assert!(
                (b.x - 40.0 * a).abs() < 1e-9 && (b.w - (10.0 + 20.0 * a)).abs() < 1e-9,
                "{b:?}"
            );
            assert!(!b.reviewed && b.track_id == k1.track_id);
        }
        assert_eq!(s.boxes(ids[2]).unwrap().len(), 1);
        // One undo takes all of it back.
        s.undo(None, "t").unwrap();
        assert!(s.boxes(ids[2]).unwrap().is_empty());
        assert_eq!(s.boxes(ids[1]).unwrap()[0].x, 0.0);
        // Without an earlier keyframe: a clear error.
        let lone = s.add_box(ids[0], &nb(5.0, Source::Person), "t").unwrap();
        assert!(s
            .interpolate(lone.id, "t")
            .unwrap_err()
            .to_string()
            .contains("no track"));
    }

    #[test]
    fn a_version_1_store_opens_and_gains_the_attribute_columns() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v1.db");
        {
            let c = Connection::open(&path).unwrap();
            // The version 1 tables as vpd 1 created them (history and images are unchanged).
            let v1 = SCHEMA
                .replace(
                    ",\n    occluded     INTEGER NOT NULL DEFAULT 0,\n    truncated    INTEGER NOT NULL DEFAULT 0,\n    merged_into  INTEGER REFERENCES boxes (id)",
                    "",
                );
            assert!(!v1.contains("occluded"));
            c.execute_batch(&v1).unwrap();
            c.execute_batch(
                "INSERT INTO images (log, topic, log_time, sha256, width, height, bytes, format) \
                 VALUES ('a.mcap', '/camera/front', 1, 'ab', 100, 80, 10, 'png');
                 INSERT INTO boxes (image_id, x, y, w, h, class_id, class_name, source, score, created_at, updated_at) \
                 VALUES (1, 1, 2, 3, 4, 0, 'car', 'model', 0.5, 'then', 'then');
                 INSERT INTO history (batch, entity, entity_id, image_id, action, before, after, actor, at) \
                 VALUES (1, 'box', 1, 1, 'create', NULL, '{}', 't', 'then');
                 PRAGMA user_version = 1;",
            )
            .unwrap();
        }
        let mut s = Store::open(&path, false).unwrap();
        let b = s.get_box(1).unwrap();
        assert_eq!(
            (b.x, b.occluded, b.truncated, b.merged_into),
            (1.0, false, false, None)
        );
        let v: i64 = s.conn.query_row("PRAGMA user_version", [], |r| r.get(0)).unwrap();
        assert_eq!(v, SCHEMA_VERSION);
        let p = s
            .update_box(
                1,
                &BoxPatch {
                    truncated: Some(true),
                    ..Default::default()
                },
                "t",
            )
            .unwrap();
        assert!(p.truncated && p.source == Source::Person);
        // History written before the columns existed still undoes.
        s.undo(None, "t").unwrap();
        assert!(!s.get_box(1).unwrap().deleted);
        drop(s);
        Store::open(&path, false).unwrap();
    }

    #[test]
    fn two_concurrent_writers_lose_no_edit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.db");
        let mut s = Store::open(&path, true).unwrap();
        let (im, _) = s.add_image(&img("a.mcap", 1)).unwrap();
        let shared = s.add_box(im, &nb(0.0, Source::Person), "t").unwrap();
        let threads: Vec<_> = (0..2)
            .map(|k| {
                let path = path.clone();
                std::thread::spawn(move || {
                    let mut s = Store::open(&path, false).unwrap();
                    for i in 0..100 {
                        s.add_box(im, &nb(i as f64, Source::Person), &format!("w{k}"))
                            .unwrap();
                        // Both writers edit the same box, each its own field.
                        let p = if k == 0 {
                            BoxPatch {
                                x: Some(i as f64),
                                ..Default::default()
                            }
                        } else {
                            BoxPatch {
                                y: Some(i as f64),
                                ..Default::default()
                            }
                        };
                        s.update_box(shared.id, &p, &format!("w{k}")).unwrap();
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        let s = Store::open(&path, false).unwrap();
        assert_eq!(s.boxes(im).unwrap().len(), 201);
        let b = s.get_box(shared.id).unwrap();
        assert_eq!((b.x, b.y), (99.0, 99.0));
        let h = s.history(Some(im)).unwrap();
        assert_eq!(h.len(), 1 + 400);
        let batches: std::collections::BTreeSet<i64> = h.iter().map(|c| c.batch).collect();
        assert_eq!(batches.len(), 401);
    }
}
