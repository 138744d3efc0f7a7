//! `vpd label writeback`: a copy of a log with the reviewed boxes of its frames added as
//! /labels/boxes (vpd.Boxes2D) and /labels/overlay (foxglove.ImageAnnotations, which Foxglove
//! draws over the camera image).

use crate::exchange::images_for;
use crate::logs::canonical;
use crate::store::{BoxSet, LabelBox, Store};
use crate::{Error, Result};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use vpd_log::{ChannelId, LogReader, LogWriter, ReadFilter};
use vpd_msgs::foxglove::{self as fg, Color, ImageAnnotations, Point2, PointsAnnotation, TextAnnotation};
use vpd_msgs::topics;
use vpd_msgs::vpd::{self as v, Box2D, Boxes2D};

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct WritebackReport {
    pub copied_messages: u64,
    pub labelled_frames: u64,
    pub boxes: u64,
    /// Topics not copied: their schema is not one vpd knows (or they were /labels/* of the input,
    /// replaced).
    pub skipped_topics: Vec<String>,
}

fn channel_for(w: &mut LogWriter, schema: &str, topic: &str) -> Result<Option<ChannelId>> {
    Ok(Some(match schema {
        "foxglove.CompressedImage" => w.channel::<fg::CompressedImage>(topic)?,
        "foxglove.RawImage" => w.channel::<fg::RawImage>(topic)?,
        "foxglove.CameraCalibration" => w.channel::<fg::CameraCalibration>(topic)?,
        "foxglove.FrameTransforms" => w.channel::<fg::FrameTransforms>(topic)?,
        "foxglove.ImageAnnotations" => w.channel::<fg::ImageAnnotations>(topic)?,
        "vpd.RadarScan" => w.channel::<v::RadarScan>(topic)?,
        "vpd.EgoState" => w.channel::<v::EgoState>(topic)?,
        "vpd.GroundTruth" => w.channel::<v::GroundTruth>(topic)?,
        "vpd.Boxes2D" => w.channel::<v::Boxes2D>(topic)?,
        "vpd.LaneEstimate" => w.channel::<v::LaneEstimate>(topic)?,
        "vpd.ControlCommand" => w.channel::<v::ControlCommand>(topic)?,
        "vpd.ControlPlan" => w.channel::<v::ControlPlan>(topic)?,
        _ => return Ok(None),
    }))
}

/// A colour per class id, distinct for the first few.
fn class_color(id: u32) -> Color {
    const P: [[f64; 3]; 6] = [
        [0.1, 0.9, 0.2],
        [1.0, 0.6, 0.0],
        [0.2, 0.6, 1.0],
        [1.0, 0.2, 0.6],
        [0.9, 0.9, 0.1],
        [0.6, 0.3, 1.0],
    ];
    let c = P[id as usize % P.len()];
    Color {
        r: c[0],
        g: c[1],
        b: c[2],
        a: 1.0,
    }
}

/// The overlay of a frame's boxes: one LINE_LOOP and one label per box.
pub fn overlay(log_time: u64, boxes: &[LabelBox]) -> ImageAnnotations {
    let ts = Some(vpd_msgs::timestamp(log_time));
    let mut a = ImageAnnotations::default();
    for b in boxes {
        let p = |x: f64, y: f64| Point2 { x, y };
        a.points.push(PointsAnnotation {
            timestamp: ts,
            r#type: fg::points_annotation::Type::LineLoop as i32,
            points: vec![
                p(b.x, b.y),
                p(b.x + b.w, b.y),
                p(b.x + b.w, b.y + b.h),
                p(b.x, b.y + b.h),
            ],
            outline_color: Some(class_color(b.class_id)),
            outline_colors: vec![],
            fill_color: None,
            thickness: 2.0,
        });
        a.texts.push(TextAnnotation {
            timestamp: ts,
            position: Some(p(b.x, (b.y - 2.0).max(0.0))),
            text: b.class_name.clone(),
            font_size: 10.0,
            text_color: Some(class_color(b.class_id)),
            background_color: Some(Color {
                r: 0.0,
                g: 0.0,
                b: 0.0,
                a: 0.6,
            }),
        });
    }
    a
}

/// Copies `log` to `out` with the store's reviewed boxes on its frames (of `camera_topic`).
pub fn writeback(store: &Store, log: &Path, out: &Path, camera_topic: &str) -> Result<WritebackReport> {
    let log_s = canonical(log)?;
    if out.exists() && canonical(out)? == log_s {
        return Err(Error::Usage(format!(
            "{}: the output must be another file than the input log",
            out.display()
        )));
    }
    let frames: BTreeMap<u64, (i64, u32, u32)> = images_for(store, BoxSet::Reviewed)?
        .into_iter()
        .filter(|i| i.log == log_s && i.topic == camera_topic)
        .map(|i| (i.log_time, (i.id, i.width, i.height)))
        .collect();
    let mut by_image: HashMap<i64, Vec<LabelBox>> = HashMap::new();
    for b in store.box_set(BoxSet::Reviewed)? {
        by_image.entry(b.image_id).or_default().push(b);
    }
    let reader = LogReader::open(log)?;
    let mut w = LogWriter::create(out)?;
    for md in reader.metadata()? {
        w.metadata(&md.name, md.metadata.clone())?;
    }
    let mut meta = BTreeMap::new();
    meta.insert("store".to_string(), store.path().display().to_string());
    meta.insert("frames".to_string(), frames.len().to_string());
    meta.insert("vpd_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    w.metadata("vpd.labels", meta)?;
    let labels_ch = w.channel::<Boxes2D>(topics::LABELS_BOXES)?;
    let overlay_ch = w.channel::<ImageAnnotations>(topics::LABELS_OVERLAY)?;
    let mut rep = WritebackReport::default();
    let mut chans: HashMap<u16, Option<ChannelId>> = HashMap::new();
    let mut written: std::collections::HashSet<u64> = Default::default();
    let mut write_labels =
        |w: &mut LogWriter, t: u64, frame_id: &str, rep: &mut WritebackReport| -> Result<()> {
            let Some(&(id, width, height)) = frames.get(&t) else {
                return Ok(());
            };
            if !written.insert(t) {
                return Ok(());
            }
            let boxes = by_image.get(&id).cloned().unwrap_or_default();
            let msg = Boxes2D {
                timestamp: Some(vpd_msgs::timestamp(t)),
                frame_id: frame_id.to_string(),
                image_width: width,
                image_height: height,
                boxes: boxes
                    .iter()
                    .map(|b| Box2D {
                        x: b.x,
                        y: b.y,
                        w: b.w,
                        h: b.h,
                        class_id: b.class_id,
                        class_name: b.class_name.clone(),
                        score: b.score,
                        source: b.source.to_msg() as i32,
                        track_id: b.track_id,
                        ..Default::default()
                    })
                    .collect(),
                model_sha256: String::new(),
            };
            w.write_to(labels_ch, t, &msg)?;
            w.write_to(overlay_ch, t, &overlay(t, &boxes))?;
            rep.labelled_frames += 1;
            rep.boxes += boxes.len() as u64;
            Ok(())
        };
    let mut failed: Option<Error> = None;
    reader.for_each(&ReadFilter::default(), |m| {
        if failed.is_some() {
            return Ok(());
        }
        let topic = m.topic();
        let r: Result<()> = (|| {
            if topic == topics::LABELS_BOXES || topic == topics::LABELS_OVERLAY {
                if !rep.skipped_topics.iter().any(|t| t == topic) {
                    rep.skipped_topics.push(topic.to_string());
                }
                return Ok(());
            }
            let ch = match chans.get(&m.channel.id) {
                Some(c) => *c,
                None => {
                    let c = channel_for(&mut w, m.schema_name(), topic)?;
                    if c.is_none() {
                        tracing::warn!(
                            "{}: {topic} carries {}, which vpd cannot copy; left out",
                            log.display(),
                            m.schema_name()
                        );
                        rep.skipped_topics.push(topic.to_string());
                    }
                    chans.insert(m.channel.id, c);
                    c
                }
            };
            if let Some(ch) = ch {
                w.write_raw(ch, m.log_time, m.publish_time, m.data)?;
                rep.copied_messages += 1;
            }
            if topic == camera_topic {
                let frame_id = <fg::CompressedImage as vpd_msgs::prost::Message>::decode(m.data)
                    .map(|c| c.frame_id)
                    .unwrap_or_default();
                write_labels(&mut w, m.log_time, &frame_id, &mut rep)?;
            }
            Ok(())
        })();
        if let Err(e) = r {
            failed = Some(e);
        }
        Ok(())
    })?;
    if let Some(e) = failed {
        return Err(e);
    }
    for &t in frames.keys() {
        write_labels(&mut w, t, "", &mut rep)?;
    }
    w.finish()?;
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::logs::{import_log, write_demo_log, DemoOptions, ImportFrom};

    #[test]
    fn reviewed_boxes_come_back_as_labels_and_overlay() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("demo.mcap");
        write_demo_log(
            &log,
            &DemoOptions {
                frames: 4,
                ..Default::default()
            },
        )
        .unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        import_log(&mut s, &log, ImportFrom::GroundTruth, topics::CAMERA_FRONT).unwrap();
        let imgs = s.images().unwrap();
        s.accept_image(imgs[1].id, "t").unwrap();
        let want = s.boxes(imgs[1].id).unwrap();
        let out = dir.path().join("out.mcap");
        let rep = writeback(&s, &log, &out, topics::CAMERA_FRONT).unwrap();
        assert_eq!((rep.labelled_frames, rep.boxes as usize), (1, want.len()));
        let r = LogReader::open(&out).unwrap();
        let labels = r
            .read::<Boxes2D>(topics::LABELS_BOXES, &ReadFilter::default())
            .unwrap();
        assert_eq!(labels.len(), 1);
        assert_eq!(labels[0].0, imgs[1].log_time);
        assert_eq!(labels[0].1.frame_id, "camera_front");
        assert_eq!(labels[0].1.boxes.len(), want.len());
        assert_eq!(labels[0].1.boxes[0].x, want[0].x);
        let ov = r
            .read::<ImageAnnotations>(topics::LABELS_OVERLAY, &ReadFilter::default())
            .unwrap();
        assert_eq!(ov[0].1.points.len(), want.len());
        assert_eq!(ov[0].1.points[0].points.len(), 4);
        let orig = LogReader::open(&log).unwrap();
        for t in [
            topics::CAMERA_FRONT,
            topics::GROUND_TRUTH_BOXES,
            topics::PERCEPTION_BOXES,
        ] {
            assert_eq!(r.count(t).unwrap(), orig.count(t).unwrap(), "{t} copied");
        }
        assert!(
            writeback(&s, &log, &log, topics::CAMERA_FRONT).is_err(),
            "never overwrites its input"
        );
    }
}
