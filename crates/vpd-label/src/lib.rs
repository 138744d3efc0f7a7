//! vpd-label owns vpd's bounding-box labels: a SQLite label store (images from logs, boxes from
//! ground truth, the model or a person, and the history of every edit); filling it from a log's
//! box topics; the review page and its HTTP server on localhost; export to and import from COCO
//! JSON, YOLO txt, Pascal VOC XML and CVAT XML, each with its own coordinate convention; writing
//! reviewed boxes back into a log; anchor boxes by k-means with IoU distance; and recall and AP@0.5
//! of the model against the labels, computed as pycocotools does.

pub mod anchors;
mod error;
pub mod eval;
pub mod exchange;
pub mod formats;
pub mod logs;
pub mod serve;
pub mod store;
pub mod writeback;

pub use error::{Error, Result};
pub use logs::{import_log, write_demo_log, DemoOptions, ImageSource, ImportFrom, ImportReport};
pub use store::{BoxPatch, BoxSet, Image, ImageFilter, LabelBox, NewBox, Progress, Source, Store};
pub use exchange::{export, import_annotations};
pub use formats::Format;
