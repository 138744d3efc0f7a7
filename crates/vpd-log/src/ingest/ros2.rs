//! ROS 2 bags in MCAP storage: sensor_msgs Image, CompressedImage and CameraInfo and radar_msgs
//! RadarScan, decoded from CDR with the message definitions stored in the bag.

use super::cdr::{self, Value};
use super::ros2msg::{self, MessageDefs};
use super::{report, IngestReport, SkipReason, Skips};
use crate::{ChannelId, Error, LogReader, LogWriter, ReadFilter, Result};
use std::collections::{hash_map::Entry, BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use vpd_msgs::{foxglove as fg, timestamp, vpd};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Image,
    CompressedImage,
    CameraInfo,
    RadarScan,
}

impl Kind {
    fn of(schema: &str) -> Option<Kind> {
        match ros2msg::normalise(schema).as_str() {
            "sensor_msgs/Image" => Some(Kind::Image),
            "sensor_msgs/CompressedImage" => Some(Kind::CompressedImage),
            "sensor_msgs/CameraInfo" => Some(Kind::CameraInfo),
            "radar_msgs/RadarScan" => Some(Kind::RadarScan),
            _ => None,
        }
    }
}

struct Route {
    kind: Kind,
    defs: MessageDefs,
    out: ChannelId,
    out_topic: String,
    last_t: Option<u64>,
}

/// The `.mcap` files of a bag: the file itself, or the sorted `.mcap` files of its folder.
pub fn bag_files(bag: &Path) -> Result<Vec<PathBuf>> {
    if bag.is_file() {
        return Ok(vec![bag.to_path_buf()]);
    }
    if !bag.is_dir() {
        return Err(Error::invalid(bag, "no such bag file or folder"));
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(bag)
        .map_err(|e| Error::io(bag, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::invalid(
            bag,
            "folder holds no .mcap file (vpd reads ROS 2 bags in MCAP storage)",
        ));
    }
    Ok(files)
}

/// Default output topic for a source topic: cameras lose `/image_raw`, `/image_rect`, `/compressed`
/// and the like; camera info goes to `<camera>/calibration`; radar loses `/scan`.
fn default_topic(kind: Kind, src: &str) -> String {
    let mut t = src.trim_end_matches('/').to_string();
    let suffixes: &[&str] = match kind {
        Kind::Image | Kind::CompressedImage => &[
            "/compressed",
            "/image_raw",
            "/image_rect_color",
            "/image_rect",
            "/image_color",
            "/image",
        ],
        Kind::CameraInfo => &["/camera_info"],
        Kind::RadarScan => &["/scan", "/radar_scan"],
    };
    for s in suffixes {
        if let Some(stripped) = t.strip_suffix(s) {
            if !stripped.is_empty() {
                t = stripped.to_string();
            }
        }
    }
    if kind == Kind::CameraInfo {
        t.push_str("/calibration");
    }
    t
}

/// Ingests a ROS 2 bag. `topic_map` overrides output topics by source topic.
pub fn ingest_ros2(
    bag: &Path,
    output: &Path,
    topic_map: &BTreeMap<String, String>,
    strict: bool,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<IngestReport> {
    let started = std::time::Instant::now();
    let files = bag_files(bag)?;
    let mut skips = Skips::new(strict);
    let mut w = LogWriter::create(output)?;
    let mut used_topics: HashMap<String, String> = HashMap::new(); // output -> source
    let mut mapping = BTreeMap::new();
    let mut unknown: BTreeMap<(String, String), u64> = BTreeMap::new();
    let mut input_bytes = 0;
    let total: u64 = files
        .iter()
        .filter_map(|f| LogReader::open(f).ok())
        .filter_map(|r| {
            r.summary()
                .and_then(|s| s.stats.as_ref())
                .map(|s| s.message_count)
        })
        .sum();
    let mut done = 0u64;
    for file in &files {
        let reader = LogReader::open(file)?;
        input_bytes += reader.bytes().len() as u64;
        let mut routes: HashMap<u16, Option<Route>> = HashMap::new();
        let mut index = 0u64;
        let mut png = Vec::new();
        reader.for_each(&ReadFilter::default(), |m| {
            index += 1;
            done += 1;
            if done.is_multiple_of(256) {
                progress(done, total);
            }
            let ch = m.channel;
            if let Entry::Vacant(slot) = routes.entry(ch.id) {
                let route = match ch.schema.as_ref().and_then(|s| Kind::of(&s.name).map(|k| (k, s))) {
                    None => None,
                    Some((kind, schema)) => {
                        if schema.encoding != "ros2msg" || ch.message_encoding != "cdr" {
                            return Err(Error::invalid(
                                file,
                                format!(
                                    "topic {}: schema encoding `{}` / message encoding `{}`; expected ros2msg / cdr",
                                    ch.topic, schema.encoding, ch.message_encoding
                                ),
                            ));
                        }
                        let text = String::from_utf8_lossy(&schema.data);
                        let defs = ros2msg::parse(&schema.name, &text)
                            .map_err(|e| Error::invalid(file, format!("schema {} of topic {}: {e}", schema.name, ch.topic)))?;
                        let mut out_topic = topic_map.get(&ch.topic).cloned().unwrap_or_else(|| default_topic(kind, &ch.topic));
                        if !topic_map.contains_key(&ch.topic) {
                            if let Some(other) = used_topics.get(&out_topic) {
                                if other != &ch.topic {
                                    // Two sources for one name (e.g. raw and compressed): keep them apart.
                                    out_topic = ch.topic.clone();
                                }
                            }
                        }
                        used_topics.insert(out_topic.clone(), ch.topic.clone());
                        mapping.insert(ch.topic.clone(), out_topic.clone());
                        let out = match kind {
                            Kind::Image | Kind::CompressedImage => w.channel::<fg::CompressedImage>(&out_topic)?,
                            Kind::CameraInfo => w.channel::<fg::CameraCalibration>(&out_topic)?,
                            Kind::RadarScan => w.channel::<vpd::RadarScan>(&out_topic)?,
                        };
                        Some(Route { kind, defs, out, out_topic, last_t: None })
                    }
                };
                slot.insert(route);
            }
            let Some(route) = routes.get_mut(&ch.id).unwrap() else {
                let ty = ch.schema.as_ref().map(|s| s.name.clone()).unwrap_or_else(|| "(no schema)".into());
                *unknown.entry((ch.topic.clone(), ty)).or_insert(0) += 1;
                return Ok(());
            };
            let pos = format!("message {index} on {} (log_time {})", ch.topic, m.log_time);
            if let Some(prev) = route.last_t {
                if m.log_time <= prev {
                    let reason = if m.log_time == prev { SkipReason::DuplicateTimestamp } else { SkipReason::NonMonotonicTimestamp };
                    return skips.skip(file, pos, reason, format!("{} ns after {prev} ns", m.log_time));
                }
            }
            let value = match cdr::decode(&route.defs, m.data) {
                Ok(v) => v,
                Err(e) => return skips.skip(file, pos, SkipReason::UndecodableMessage, e),
            };
            let stamp = header_ns(&value).unwrap_or(m.log_time);
            let frame_id = value.path("header.frame_id").and_then(Value::as_str).unwrap_or("").to_string();
            let written = match route.kind {
                Kind::CompressedImage => compressed(&value, stamp, frame_id).map(|msg| w.write_to(route.out, m.log_time, &msg)),
                Kind::Image => raw_to_png(&value, &mut png).map(|()| {
                    let msg = fg::CompressedImage { timestamp: Some(timestamp(stamp)), frame_id, data: png.clone(), format: "png".into() };
                    w.write_to(route.out, m.log_time, &msg)
                }),
                Kind::CameraInfo => camera_info(&value, stamp, frame_id).map(|msg| w.write_to(route.out, m.log_time, &msg)),
                Kind::RadarScan => radar(&value, stamp, frame_id).map(|msg| w.write_to(route.out, m.log_time, &msg)),
            };
            match written {
                Ok(r) => {
                    r?;
                    route.last_t = Some(m.log_time);
                    Ok(())
                }
                Err(e) => skips.skip(file, pos, SkipReason::UndecodableMessage, format!("{} -> {}: {e}", ch.topic, route.out_topic)),
            }
        })?;
    }
    progress(done, total);
    let mut meta = BTreeMap::new();
    meta.insert("ros2_bag".to_string(), bag.display().to_string());
    meta.insert("vpd_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    for (s, d) in &mapping {
        meta.insert(format!("topic:{s}"), d.clone());
    }
    w.metadata("vpd.source", meta)?;
    let stats = w.finish()?;
    for ((topic, ty), n) in unknown {
        // Counted as its messages, listed once per topic.
        skips.record(
            super::Skipped {
                source: bag.to_path_buf(),
                position: format!("topic {topic}"),
                reason: SkipReason::UnknownType,
                detail: format!("{n} messages of type {ty}"),
            },
            n,
        );
    }
    let rep = report(output, stats, skips, mapping, input_bytes, started);
    Ok(rep)
}

fn header_ns(v: &Value) -> Option<u64> {
    let sec = v.path("header.stamp.sec")?.as_f64()?;
    let nsec = v.path("header.stamp.nanosec")?.as_f64()?;
    (sec >= 0.0).then(|| sec as u64 * 1_000_000_000 + nsec as u64)
}

fn field<'v, 'a>(v: &'v Value<'a>, name: &str) -> std::result::Result<&'v Value<'a>, String> {
    v.get(name).ok_or_else(|| format!("field `{name}` missing"))
}

fn compressed(v: &Value, stamp: u64, frame_id: String) -> std::result::Result<fg::CompressedImage, String> {
    let data = field(v, "data")?
        .as_bytes()
        .ok_or("field `data` is not a byte array")?;
    let fmt = field(v, "format")?.as_str().unwrap_or("").to_ascii_lowercase();
    // ROS image_transport writes e.g. "rgb8; jpeg compressed bgr8"; Foxglove wants the codec.
    let format = if fmt.contains("png") {
        "png"
    } else if fmt.contains("jpeg") || fmt.contains("jpg") {
        "jpeg"
    } else if fmt.contains("webp") {
        "webp"
    } else {
        match image::guess_format(data) {
            Ok(image::ImageFormat::Png) => "png",
            Ok(image::ImageFormat::Jpeg) => "jpeg",
            _ => return Err(format!("unknown compressed format `{fmt}`")),
        }
    };
    Ok(fg::CompressedImage {
        timestamp: Some(timestamp(stamp)),
        frame_id,
        data: data.to_vec(),
        format: format.into(),
    })
}

/// sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) to PNG, as RGB or grey, row padding removed.
fn raw_to_png(v: &Value, out: &mut Vec<u8>) -> std::result::Result<(), String> {
    let width = field(v, "width")?.as_u64().ok_or("bad width")? as usize;
    let height = field(v, "height")?.as_u64().ok_or("bad height")? as usize;
    let step = field(v, "step")?.as_u64().ok_or("bad step")? as usize;
    let enc = field(v, "encoding")?.as_str().unwrap_or("").to_string();
    let data = field(v, "data")?
        .as_bytes()
        .ok_or("field `data` is not a byte array")?;
    let (channels, order): (usize, Option<[usize; 3]>) = match enc.as_str() {
        "rgb8" => (3, Some([0, 1, 2])),
        "bgr8" => (3, Some([2, 1, 0])),
        "rgba8" => (4, Some([0, 1, 2])),
        "bgra8" => (4, Some([2, 1, 0])),
        "mono8" | "8UC1" => (1, None),
        other => {
            return Err(format!(
                "image encoding `{other}` not supported (rgb8, bgr8, rgba8, bgra8, mono8)"
            ))
        }
    };
    // Checked: width, height and step come from the message and may be near 2^64.
    let row = width.checked_mul(channels);
    let needed = row.and_then(|row| step.checked_mul(height.checked_sub(1)?)?.checked_add(row));
    let too_big = |n: usize| n > u32::MAX as usize;
    if width == 0
        || height == 0
        || too_big(width)
        || too_big(height)
        || row.is_none_or(|row| step < row)
        || needed.is_none_or(|n| data.len() < n)
    {
        return Err(format!(
            "{width}x{height} {enc} with step {step} needs more than the {} data bytes",
            data.len()
        ));
    }
    let out_ch = if order.is_some() { 3 } else { 1 };
    let mut pixels = Vec::with_capacity(width * height * out_ch);
    for row in 0..height {
        let r = &data[row * step..row * step + width * channels];
        match order {
            Some([a, b, c]) => {
                for px in r.chunks_exact(channels) {
                    pixels.extend_from_slice(&[px[a], px[b], px[c]]);
                }
            }
            None => pixels.extend_from_slice(r),
        }
    }
    out.clear();
    let color = if out_ch == 3 {
        image::ExtendedColorType::Rgb8
    } else {
        image::ExtendedColorType::L8
    };
    use image::ImageEncoder;
    image::codecs::png::PngEncoder::new(&mut *out)
        .write_image(&pixels, width as u32, height as u32, color)
        .map_err(|e| format!("PNG encoding failed: {e}"))
}

fn doubles(v: &Value, name: &str) -> std::result::Result<Vec<f64>, String> {
    let a = field(v, name)?
        .as_array()
        .ok_or_else(|| format!("field `{name}` is not an array"))?;
    a.iter()
        .map(|x| {
            x.as_f64()
                .ok_or_else(|| format!("field `{name}` holds a non-number"))
        })
        .collect()
}

fn camera_info(
    v: &Value,
    stamp: u64,
    frame_id: String,
) -> std::result::Result<fg::CameraCalibration, String> {
    Ok(fg::CameraCalibration {
        timestamp: Some(timestamp(stamp)),
        frame_id,
        width: field(v, "width")?.as_u64().ok_or("bad width")? as u32,
        height: field(v, "height")?.as_u64().ok_or("bad height")? as u32,
        distortion_model: field(v, "distortion_model")?.as_str().unwrap_or("").to_string(),
        d: doubles(v, "d")?,
        k: doubles(v, "k")?,
        r: doubles(v, "r")?,
        p: doubles(v, "p")?,
    })
}

fn radar(v: &Value, stamp: u64, frame_id: String) -> std::result::Result<vpd::RadarScan, String> {
    // radar_msgs names the array `returns`; some writers use `points`.
    let returns = v
        .get("returns")
        .or_else(|| v.get("points"))
        .and_then(Value::as_array)
        .ok_or("no `returns` array of radar_msgs/RadarReturn")?;
    let mut targets = Vec::with_capacity(returns.len());
    for (i, r) in returns.iter().enumerate() {
        let g = |n: &str| {
            r.get(n)
                .and_then(Value::as_f64)
                .ok_or_else(|| format!("return {i}: field `{n}` missing"))
        };
        let range = g("range")?;
        if !range.is_finite() || range < 0.0 {
            return Err(format!(
                "return {i}: range {range} is not a finite non-negative number"
            ));
        }
        targets.push(vpd::RadarTarget {
            id: i as u32 + 1,
            range_m: range,
            range_rate_mps: g("doppler_velocity")?,
            azimuth_rad: g("azimuth")?,
            strength: g("amplitude").unwrap_or(0.0),
        });
    }
    Ok(vpd::RadarScan {
        timestamp: Some(timestamp(stamp)),
        frame_id,
        targets,
        max_range_m: 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_topics() {
        assert_eq!(
            default_topic(Kind::Image, "/camera/front/image_raw"),
            "/camera/front"
        );
        assert_eq!(
            default_topic(Kind::CompressedImage, "/camera/front/image_raw/compressed"),
            "/camera/front"
        );
        assert_eq!(
            default_topic(Kind::CameraInfo, "/camera/front/camera_info"),
            "/camera/front/calibration"
        );
        assert_eq!(
            default_topic(Kind::RadarScan, "/radar/front/scan"),
            "/radar/front"
        );
    }
}
