//! vpd-label owns vpd's bounding-box labels: a SQLite label store (images from logs, boxes from
//! ground truth, the model or a person, and the history of every edit); filling it from a log's
//! box topics; the review page and its HTTP server on localhost; export to and import from COCO
//! JSON, Ultralytics YOLO, Pascal VOC XML and CVAT XML, each in the layout its tools read and with
//! its own coordinate convention, split into train and val; writing
//! reviewed boxes back into a log; anchor boxes by k-means with IoU distance; and recall and AP@0.5
//! of the model against the labels, computed as pycocotools does.
//!
//! The flow, as `vpd label` runs it:
//! ```text
//! vpd label import LOG --store S --from ground-truth|perception|labels   frames + boxes -> store
//! vpd label serve S                                                      review on 127.0.0.1
//! vpd label export S --format coco|yolo|voc|cvat --out DIR [--val-fraction 0.2 --split-by frame|log]
//! vpd label import-annotations DIR --format F --store S                  and back in
//! vpd label writeback S LOG -o OUT                                       /labels/boxes, /labels/overlay
//! vpd label anchors S --k 3                                              anchor sizes, mean IoU
//! vpd label eval S --pred model --truth person                           recall, ap50
//! ```
//!
//! Box sets ([`BoxSet`]): the labels are the active boxes a person reviewed (accepted, drew or
//! corrected); a source's set is everything it produced, so a model box a person deleted or
//! corrected still counts as a prediction in evaluation.

pub mod anchors;
mod error;
pub mod eval;
pub mod exchange;
pub mod formats;
mod http;
pub mod logs;
pub mod serve;
pub mod store;
pub mod writeback;

pub use error::{Error, Result};
pub use exchange::{export, import_annotations, ExportOptions, Split, SplitBy};
pub use formats::Format;
pub use logs::{
    import_log, import_log_between, write_demo_log, DemoOptions, ImageSource, ImportFrom, ImportReport,
};
pub use store::{BoxPatch, BoxSet, Image, ImageFilter, LabelBox, NewBox, Progress, Source, Store};
