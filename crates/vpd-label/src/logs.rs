//! Between logs and the store: importing frames and boxes, reading an image's bytes back, and a
//! small demo log (camera frames with ground-truth and model boxes) for trying the tools and for
//! tests.

use crate::store::{Image, NewBox, Source, Store};
use crate::{Error, Result};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use vpd_log::{LogReader, LogWriter, ReadFilter};
use vpd_msgs::foxglove::CompressedImage;
use vpd_msgs::topics;
use vpd_msgs::vpd::{Box2D, BoxSource, Boxes2D};

/// Which box topic an import reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImportFrom {
    GroundTruth,
    Perception,
    Labels,
}

impl ImportFrom {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "ground-truth" => Some(Self::GroundTruth),
            "perception" | "model" => Some(Self::Perception),
            "labels" => Some(Self::Labels),
            _ => None,
        }
    }
    pub fn topic(self) -> &'static str {
        match self {
            Self::GroundTruth => topics::GROUND_TRUTH_BOXES,
            Self::Perception => topics::PERCEPTION_BOXES,
            Self::Labels => topics::LABELS_BOXES,
        }
    }
}

/// What an import did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ImportReport {
    pub frames: u64,
    pub new_images: u64,
    pub boxes: u64,
    /// Box messages whose log_time matched no camera frame.
    pub unmatched_messages: u64,
    /// Frames whose boxes from this topic were imported before (left as they are).
    pub already_imported: u64,
    /// Whether the log has the box topic at all.
    pub topic_present: bool,
}

pub fn sha256_hex(data: &[u8]) -> String {
    hex::encode(Sha256::digest(data))
}

/// Width, height and format of an encoded image, from its header.
pub fn probe(data: &[u8], what: &dyn Fn() -> String) -> Result<(u32, u32, String)> {
    let r = image::ImageReader::new(std::io::Cursor::new(data))
        .with_guessed_format()
        .map_err(|e| Error::Usage(format!("{}: {e}", what())))?;
    let fmt = match r.format() {
        Some(image::ImageFormat::Png) => "png",
        Some(image::ImageFormat::Jpeg) => "jpeg",
        _ => return Err(Error::Usage(format!("{}: expected a PNG or JPEG image", what()))),
    };
    let (w, h) = r
        .into_dimensions()
        .map_err(|e| Error::Usage(format!("{}: {e}", what())))?;
    Ok((w, h, fmt.to_string()))
}

/// Canonical path string of a log, as the store keeps it.
pub fn canonical(path: &Path) -> Result<String> {
    let c = std::fs::canonicalize(path).map_err(|e| Error::io(path, e))?;
    Ok(c.to_string_lossy().into_owned())
}

/// Fills the store from a log: every frame of `camera_topic`, and the boxes of `from`'s topic
/// joined to the frames on log_time. One transaction; frames already stored are kept, and a
/// frame's boxes from the same topic are imported once.
pub fn import_log(
    store: &mut Store,
    log: &Path,
    from: ImportFrom,
    camera_topic: &str,
) -> Result<ImportReport> {
    import_log_between(store, log, from, camera_topic, None, None)
}

/// [`import_log`] of the frames (and their boxes) with log time in `[start, end)` only.
pub fn import_log_between(
    store: &mut Store,
    log: &Path,
    from: ImportFrom,
    camera_topic: &str,
    start: Option<u64>,
    end: Option<u64>,
) -> Result<ImportReport> {
    let range = ReadFilter::default().between(start, end);
    let reader = LogReader::open(log)?;
    let log_s = canonical(log)?;
    let present = reader.topics()?;
    // Checked first: a filter naming no topic of the log reads every topic.
    if !present.iter().any(|(t, _)| t == camera_topic) {
        return Err(Error::Usage(format!(
            "{}: no frames on {camera_topic}",
            log.display()
        )));
    }
    let mut frames: Vec<Image> = Vec::new();
    let mut err = None;
    let mut index = 0u64;
    reader.for_each_decoded::<CompressedImage, _>(
        &ReadFilter::topic(camera_topic).between(start, end),
        |t, m| {
            index += 1;
            if err.is_some() {
                return Ok(());
            }
            let what = || {
                format!(
                    "{}: {camera_topic} message {index} at log_time {t}",
                    log.display()
                )
            };
            match probe(&m.data, &what) {
                Ok((w, h, fmt)) => frames.push(Image {
                    id: 0,
                    log: log_s.clone(),
                    topic: camera_topic.to_string(),
                    log_time: t,
                    sha256: sha256_hex(&m.data),
                    width: w,
                    height: h,
                    bytes: m.data.len() as u64,
                    format: fmt,
                    reviewed: false,
                }),
                Err(e) => err = Some(e),
            }
            Ok(())
        },
    )?;
    if let Some(e) = err {
        return Err(e);
    }
    let topic = from.topic();
    let boxes: Vec<(u64, Boxes2D)> = if present.iter().any(|(t, _)| t == topic) {
        reader.read::<Boxes2D>(topic, &range)?
    } else {
        Vec::new()
    };
    if frames.is_empty() {
        let within = match (start, end) {
            (None, None) => String::new(),
            (s, e) => format!(
                " in log time [{}, {}) ns",
                s.map_or("start".to_string(), |t| t.to_string()),
                e.map_or("end".to_string(), |t| t.to_string())
            ),
        };
        return Err(Error::Usage(format!(
            "{}: no frames on {camera_topic}{within}",
            log.display()
        )));
    }
    let topic_present = present.iter().any(|(t, _)| t == topic);
    let mut report = ImportReport {
        frames: frames.len() as u64,
        topic_present,
        ..Default::default()
    };
    store.batch(|tx| {
        let mut ids = HashMap::new();
        for f in &frames {
            let (id, new) = tx.add_image(f)?;
            report.new_images += new as u64;
            ids.insert(f.log_time, id);
        }
        for (t, msg) in &boxes {
            let Some(&image_id) = ids.get(t) else {
                report.unmatched_messages += 1;
                continue;
            };
            let (default_source, reviewed) = match from {
                ImportFrom::GroundTruth => (Source::GroundTruth, false),
                ImportFrom::Perception => (Source::Model, false),
                ImportFrom::Labels => (Source::Person, true),
            };
            if tx.has_boxes_from(image_id, default_source, topic)? {
                report.already_imported += 1;
                continue;
            }
            for b in &msg.boxes {
                let source = if from == ImportFrom::Labels {
                    match b.source() {
                        BoxSource::GroundTruth => Source::GroundTruth,
                        BoxSource::Model => Source::Model,
                        _ => Source::Person,
                    }
                } else {
                    default_source
                };
                let class_name = if b.class_name.is_empty() {
                    format!("class{}", b.class_id)
                } else {
                    b.class_name.clone()
                };
                let nb = NewBox {
                    x: b.x,
                    y: b.y,
                    w: b.w,
                    h: b.h,
                    class_id: Some(b.class_id),
                    class_name,
                    source,
                    // Ground truth and people without a score are certain.
                    score: if from == ImportFrom::Perception || b.score > 0.0 {
                        b.score
                    } else {
                        1.0
                    },
                    model_sha256: msg.model_sha256.clone(),
                    track_id: b.track_id,
                    reviewed,
                    origin: topic.to_string(),
                    occluded: false,
                    truncated: false,
                };
                tx.add_box(image_id, &nb, "import").map_err(|e| match e {
                    Error::Usage(m) => Error::invalid(log, format!("{topic} at log_time {t}"), m),
                    e => e,
                })?;
                report.boxes += 1;
            }
            if reviewed {
                tx.set_image_reviewed(image_id, true)?;
            }
        }
        Ok(())
    })?;
    Ok(report)
}

/// Reads images' bytes, keeping each log open (memory-mapped) between calls.
#[derive(Default)]
pub struct ImageSource {
    readers: HashMap<String, LogReader>,
}

impl ImageSource {
    pub fn new() -> Self {
        Self::default()
    }

    /// The encoded bytes of an image and its MIME type.
    pub fn bytes(&mut self, img: &Image) -> Result<(Vec<u8>, &'static str)> {
        let mime = if img.format == "jpeg" {
            "image/jpeg"
        } else {
            "image/png"
        };
        if img.topic.is_empty() {
            // Only the file that was imported: a file that appears at that path later (another
            // file put there, or one imported without its file) is refused.
            let data = read_image_file(Path::new(&img.log), img.bytes)?;
            if img.sha256.is_empty() {
                return Err(Error::NotFound(format!(
                    "{}: imported without its file, so there is nothing to check it against",
                    img.log
                )));
            }
            if sha256_hex(&data) != img.sha256 {
                return Err(Error::NotFound(format!(
                    "{}: changed since it was imported (sha256 {}, imported {})",
                    img.log,
                    &sha256_hex(&data)[..12],
                    img.sha256.get(..12).unwrap_or(&img.sha256)
                )));
            }
            return Ok((data, mime));
        }
        if !self.readers.contains_key(&img.log) {
            let r = LogReader::open(&img.log)?;
            self.readers.insert(img.log.clone(), r);
        }
        let r = &self.readers[&img.log];
        let filter = ReadFilter::topic(&img.topic).between(Some(img.log_time), Some(img.log_time + 1));
        let msgs = r.read::<CompressedImage>(&img.topic, &filter)?;
        let (_, m) = msgs.into_iter().next().ok_or_else(|| {
            Error::NotFound(format!(
                "{}: no {} message at log_time {}",
                img.log, img.topic, img.log_time
            ))
        })?;
        Ok((m.data, mime))
    }
}

/// Reads a stored file image, at most its imported size plus one byte (a larger file is not the
/// one imported) and only from a regular file (not a FIFO or a device).
fn read_image_file(path: &Path, imported_bytes: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let meta = f.metadata().map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::NotFound(format!("{}: not a regular file", path.display())));
    }
    let cap = imported_bytes.max(1).saturating_add(1);
    let mut data = Vec::with_capacity(meta.len().min(cap) as usize);
    f.take(cap)
        .read_to_end(&mut data)
        .map_err(|e| Error::io(path, e))?;
    Ok(data)
}

/// File name of an image when exported: unique per image, stable across exports.
pub fn export_name(img: &Image) -> String {
    let ext = if img.format == "jpeg" { "jpg" } else { "png" };
    if img.topic.is_empty() {
        let stem = Path::new(&img.log)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        // An image imported without its file (a VOC or COCO set that lacks it) has no sha256:
        // its source path names it instead.
        let id = match img.sha256.get(..8) {
            Some(h) => h.to_string(),
            None => sha256_hex(img.log.as_bytes())[..8].to_string(),
        };
        format!("{stem}_{id}.{ext}")
    } else {
        let stem = Path::new(&img.log)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        format!("{stem}_{:020}.{ext}", img.log_time)
    }
}

/// Options of the demo log.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub frames: u32,
    pub width: u32,
    pub height: u32,
    pub seed: u64,
    /// JPEG frames instead of PNG.
    pub jpeg: bool,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            frames: 8,
            width: 228,
            height: 228,
            seed: 1,
            jpeg: false,
        }
    }
}

/// Writes a small log: camera frames with one to three cars drawn as rectangles, their boxes on
/// /ground_truth/boxes, and noisy, sometimes missing or spurious, boxes on /perception/boxes as a
/// model would give. Deterministic for a seed.
pub fn write_demo_log(path: &Path, o: &DemoOptions) -> Result<PathBuf> {
    let mut rng = o
        .seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = move || {
        // xorshift64*: enough for test scenes, no dependency.
        rng ^= rng >> 12;
        rng ^= rng << 25;
        rng ^= rng >> 27;
        (rng.wrapping_mul(2685821657736338717) >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut w = LogWriter::create(path)?;
    let classes = ["car", "truck"];
    for f in 0..o.frames {
        let t = 1_000_000_000 + f as u64 * 50_000_000;
        let mut img = image::RgbImage::from_pixel(o.width, o.height, image::Rgb([90, 90, 95]));
        let n = 1 + (next() * 3.0) as usize;
        let mut gt = Vec::new();
        let mut md = Vec::new();
        for k in 0..n {
            let bw = (12.0 + next() * 0.3 * o.width as f64).round();
            let bh = (10.0 + next() * 0.25 * o.height as f64).round();
            let bx = (next() * (o.width as f64 - bw)).floor();
            let by = (next() * (o.height as f64 - bh)).floor();
            let c = (next() * 2.0) as u32;
            let col = if c == 0 { [200, 30, 30] } else { [30, 30, 200] };
            for yy in by as u32..(by + bh) as u32 {
                for xx in bx as u32..(bx + bw) as u32 {
                    img.put_pixel(xx, yy, image::Rgb(col));
                }
            }
            let b = Box2D {
                x: bx,
                y: by,
                w: bw,
                h: bh,
                class_id: c,
                class_name: classes[c as usize].into(),
                score: 1.0,
                source: BoxSource::GroundTruth as i32,
                track_id: k as u32 + 1,
                ..Default::default()
            };
            gt.push(b.clone());
            if next() < 0.85 {
                // Jitter of up to ±8% of the box's size on each edge: most IoUs stay above 0.5.
                let (r1, r2, r3, r4) = (next() - 0.5, next() - 0.5, next() - 0.5, next() - 0.5);
                let x0 = (bx + r1 * 0.16 * bw).max(0.0);
                let y0 = (by + r2 * 0.16 * bh).max(0.0);
                let x1 = bx + bw + r3 * 0.16 * bw;
                let y1 = by + bh + r4 * 0.16 * bh;
                md.push(Box2D {
                    x: x0,
                    y: y0,
                    w: x1 - x0,
                    h: y1 - y0,
                    score: 0.3 + 0.7 * next(),
                    source: BoxSource::Model as i32,
                    track_id: 0,
                    ..b
                });
            }
        }
        if next() < 0.3 {
            md.push(Box2D {
                x: next() * o.width as f64 * 0.8,
                y: next() * o.height as f64 * 0.8,
                w: 15.0,
                h: 12.0,
                class_id: 0,
                class_name: "car".into(),
                score: 0.1 + 0.5 * next(),
                source: BoxSource::Model as i32,
                ..Default::default()
            });
        }
        let mut data = Vec::new();
        let fmt = if o.jpeg {
            image::ImageFormat::Jpeg
        } else {
            image::ImageFormat::Png
        };
        img.write_to(&mut std::io::Cursor::new(&mut data), fmt)
            .map_err(|e| Error::Usage(format!("encoding demo frame {f}: {e}")))?;
        let ts = Some(vpd_msgs::timestamp(t));
        w.write(
            topics::CAMERA_FRONT,
            t,
            &CompressedImage {
                timestamp: ts,
                frame_id: "camera_front".into(),
                data,
                format: if o.jpeg { "jpeg".into() } else { "png".into() },
            },
        )?;
        let mk = |boxes: Vec<Box2D>, sha: &str| Boxes2D {
            timestamp: ts,
            frame_id: "camera_front".into(),
            image_width: o.width,
            image_height: o.height,
            boxes,
            model_sha256: sha.into(),
        };
        w.write(topics::GROUND_TRUTH_BOXES, t, &mk(gt, ""))?;
        w.write(topics::PERCEPTION_BOXES, t, &mk(md, "demo-model"))?;
    }
    w.finish()?;
    Ok(path.to_path_buf())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_image_imported_without_its_file_still_has_an_export_name() {
        // A VOC set whose JPEGImages lacks the file: stored with no pixels and no sha256.
        let mut img = Image {
            id: 1,
            log: "voc/Annotations/a.jpg".into(),
            topic: String::new(),
            log_time: 0,
            sha256: String::new(),
            width: 100,
            height: 80,
            bytes: 0,
            format: "jpeg".into(),
            reviewed: false,
        };
        let name = export_name(&img);
        assert!(name.starts_with("a_") && name.ends_with(".jpg"), "{name}");
        assert_eq!(name, export_name(&img), "stable");
        img.sha256 = "0123456789abcdef".into();
        assert_eq!(export_name(&img), "a_01234567.jpg");
    }

    #[test]
    fn import_joins_boxes_to_frames_once() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("demo.mcap");
        write_demo_log(
            &log,
            &DemoOptions {
                frames: 5,
                ..Default::default()
            },
        )
        .unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let r = import_log(&mut s, &log, ImportFrom::GroundTruth, topics::CAMERA_FRONT).unwrap();
        assert_eq!((r.frames, r.new_images, r.unmatched_messages), (5, 5, 0));
        assert!(r.boxes >= 5);
        let again = import_log(&mut s, &log, ImportFrom::GroundTruth, topics::CAMERA_FRONT).unwrap();
        assert_eq!((again.new_images, again.boxes, again.already_imported), (0, 0, 5));
        let m = import_log(&mut s, &log, ImportFrom::Perception, topics::CAMERA_FRONT).unwrap();
        assert_eq!(m.new_images, 0);
        let imgs = s.images().unwrap();
        assert_eq!(imgs.len(), 5);
        assert_eq!(
            (imgs[0].width, imgs[0].height, imgs[0].format.as_str()),
            (228, 228, "png")
        );
        let mut src = ImageSource::new();
        let (bytes, mime) = src.bytes(&imgs[2]).unwrap();
        assert_eq!(mime, "image/png");
        assert_eq!(sha256_hex(&bytes), imgs[2].sha256);
        let model = s.box_set(crate::BoxSet::Source(Source::Model)).unwrap();
        assert!(model
            .iter()
            .all(|b| b.model_sha256 == "demo-model" && b.score < 1.0));
    }

    #[test]
    fn import_of_a_log_without_frames_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("empty.mcap");
        let mut w = LogWriter::create(&log).unwrap();
        w.write(topics::GROUND_TRUTH_BOXES, 1, &Boxes2D::default())
            .unwrap();
        w.finish().unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let e = import_log(&mut s, &log, ImportFrom::GroundTruth, topics::CAMERA_FRONT).unwrap_err();
        assert!(e.to_string().contains("no frames on /camera/front"), "{e}");
    }
}
