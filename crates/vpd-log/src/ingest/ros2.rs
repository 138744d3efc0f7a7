//! ROS 2 bags in MCAP or sqlite3 (`.db3`) storage: sensor_msgs Image, CompressedImage and
//! CameraInfo and radar_msgs RadarScan, decoded from CDR with the message definitions stored in
//! the bag, or vpd's own copies of those four (ros2msg::builtin) where the bag stores none (`.db3`
//! before Iron).

use super::cdr::{self, Value};
use super::ros2msg::{self, MessageDefs};
use super::sqlite;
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

/// How a bag file stores its messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// MCAP (`.mcap`), the default since ROS 2 Iron: message definitions in the schemas.
    Mcap,
    /// SQLite 3 (`.db3`), the default before Iron: tables `topics` and `messages`, and since
    /// Iron `message_definitions`; older files store no definitions.
    Sqlite3,
}

impl Storage {
    fn of(path: &Path) -> Option<Storage> {
        match path.extension().and_then(|x| x.to_str()) {
            Some("mcap") => Some(Storage::Mcap),
            Some("db3") => Some(Storage::Sqlite3),
            _ => None,
        }
    }
}

/// A bag file name's split index: `bag_10.db3` -> (`bag_`, 10), so that `bag_2` sorts before
/// `bag_10` (rosbag2 numbers its splits; each holds the next stretch of time).
fn split_key(p: &Path) -> (String, u64, String) {
    let name = p
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stem = p
        .file_stem()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let digits = stem.len() - stem.trim_end_matches(|c: char| c.is_ascii_digit()).len();
    let (prefix, n) = stem.split_at(stem.len() - digits);
    (prefix.to_string(), n.parse().unwrap_or(0), name)
}

/// The files of a bag: the file itself (`.mcap` or `.db3`; another name is read as MCAP), or the
/// `.mcap` or `.db3` files of its folder, in split order.
pub fn bag_files(bag: &Path) -> Result<Vec<(PathBuf, Storage)>> {
    if bag.is_file() {
        return Ok(vec![(
            bag.to_path_buf(),
            Storage::of(bag).unwrap_or(Storage::Mcap),
        )]);
    }
    if !bag.is_dir() {
        return Err(Error::invalid(bag, "no such bag file or folder"));
    }
    let entries: Vec<PathBuf> = std::fs::read_dir(bag)
        .map_err(|e| Error::io(bag, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    let mut files: Vec<(PathBuf, Storage)> = entries
        .iter()
        .filter_map(|p| Storage::of(p).map(|s| (p.clone(), s)))
        .collect();
    files.sort_by_key(|(p, _)| split_key(p));
    if files.iter().any(|(_, s)| *s != files[0].1) {
        return Err(Error::invalid(
            bag,
            "folder holds both .mcap and .db3 files: expected one bag (give the file to read)",
        ));
    }
    if files.is_empty() {
        let compressed = entries.iter().any(|p| {
            let n = p.to_string_lossy();
            n.ends_with(".db3.zstd") || n.ends_with(".mcap.zstd")
        });
        return Err(Error::invalid(
            bag,
            if compressed {
                "folder holds only zstd-compressed bag files: decompress them first (`ros2 bag decompress`)"
            } else {
                "folder holds no .mcap or .db3 file (vpd reads ROS 2 bags in MCAP or sqlite3 storage)"
            },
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

/// A topic of a bag as its storage describes it.
struct BagTopic<'a> {
    name: &'a str,
    /// `sensor_msgs/msg/Image`.
    type_name: &'a str,
    message_encoding: &'a str,
    /// The stored definition (encoding, text); None when the file stores none (a `.db3` bag
    /// before Iron, or a definition rosbag2 could not find), then vpd's own is used.
    definition: Option<(&'a str, &'a str)>,
}

/// The messages of a bag's files into one log: the same path for every storage.
struct Converter<'m> {
    topic_map: &'m BTreeMap<String, String>,
    w: LogWriter,
    skips: Skips,
    used_topics: HashMap<String, String>, // output -> source
    mapping: BTreeMap<String, String>,
    unknown: BTreeMap<(String, String), u64>,
    png: Vec<u8>,
}

impl Converter<'_> {
    /// The route of a topic's messages; None for a type vpd does not ingest (counted as skipped).
    fn route(&mut self, file: &Path, t: &BagTopic) -> Result<Option<Route>> {
        let Some(kind) = Kind::of(t.type_name) else {
            return Ok(None);
        };
        if t.message_encoding != "cdr" {
            return Err(Error::invalid(
                file,
                format!(
                    "topic {} ({}): message encoding `{}`; expected cdr",
                    t.name, t.type_name, t.message_encoding
                ),
            ));
        }
        let defs = match t.definition {
            Some(("ros2msg", text)) => ros2msg::parse(t.type_name, text),
            Some((enc, _)) => {
                return Err(Error::invalid(
                    file,
                    format!(
                        "topic {} ({}): schema encoding `{enc}`; expected ros2msg",
                        t.name, t.type_name
                    ),
                ))
            }
            None => match ros2msg::builtin(t.type_name) {
                Some(text) => ros2msg::parse(t.type_name, &text),
                None => {
                    return Err(Error::invalid(
                        file,
                        format!(
                            "topic {}: no message definition of {} in the bag, and vpd has none built in",
                            t.name, t.type_name
                        ),
                    ))
                }
            },
        }
        .map_err(|e| Error::invalid(file, format!("schema {} of topic {}: {e}", t.type_name, t.name)))?;
        let mut out_topic = self
            .topic_map
            .get(t.name)
            .cloned()
            .unwrap_or_else(|| default_topic(kind, t.name));
        if !self.topic_map.contains_key(t.name) {
            if let Some(other) = self.used_topics.get(&out_topic) {
                if other != t.name {
                    // Two sources for one name (e.g. raw and compressed): keep them apart.
                    out_topic = t.name.to_string();
                }
            }
        }
        self.used_topics.insert(out_topic.clone(), t.name.to_string());
        self.mapping.insert(t.name.to_string(), out_topic.clone());
        let out = match kind {
            Kind::Image | Kind::CompressedImage => self.w.channel::<fg::CompressedImage>(&out_topic)?,
            Kind::CameraInfo => self.w.channel::<fg::CameraCalibration>(&out_topic)?,
            Kind::RadarScan => self.w.channel::<vpd::RadarScan>(&out_topic)?,
        };
        Ok(Some(Route {
            kind,
            defs,
            out,
            out_topic,
            last_t: None,
        }))
    }

    /// One message of `topic` (the `index`th of `file`), converted and written or skipped.
    /// `topic` is (name, type).
    fn message(
        &mut self,
        file: &Path,
        index: u64,
        route: &mut Option<Route>,
        (topic, type_name): (&str, &str),
        log_time: u64,
        data: &[u8],
    ) -> Result<()> {
        let Some(route) = route else {
            *self
                .unknown
                .entry((topic.to_string(), type_name.to_string()))
                .or_insert(0) += 1;
            return Ok(());
        };
        let w = &mut self.w;
        let skips = &mut self.skips;
        let pos = format!("message {index} on {topic} (log_time {log_time})");
        if let Some(prev) = route.last_t {
            if log_time <= prev {
                let reason = if log_time == prev {
                    SkipReason::DuplicateTimestamp
                } else {
                    SkipReason::NonMonotonicTimestamp
                };
                return skips.skip(file, pos, reason, format!("{log_time} ns after {prev} ns"));
            }
        }
        let value = match cdr::decode(&route.defs, data) {
            Ok(v) => v,
            Err(e) => return skips.skip(file, pos, SkipReason::UndecodableMessage, e),
        };
        let stamp = header_ns(&value).unwrap_or(log_time);
        let frame_id = value
            .path("header.frame_id")
            .and_then(Value::as_str)
            .unwrap_or("")
            .to_string();
        let png = &mut self.png;
        let written = match route.kind {
            Kind::CompressedImage => {
                compressed(&value, stamp, frame_id).map(|msg| w.write_to(route.out, log_time, &msg))
            }
            Kind::Image => raw_to_png(&value, png).map(|()| {
                let msg = fg::CompressedImage {
                    timestamp: Some(timestamp(stamp)),
                    frame_id,
                    data: png.clone(),
                    format: "png".into(),
                };
                w.write_to(route.out, log_time, &msg)
            }),
            Kind::CameraInfo => {
                camera_info(&value, stamp, frame_id).map(|msg| w.write_to(route.out, log_time, &msg))
            }
            Kind::RadarScan => {
                radar(&value, stamp, frame_id).map(|msg| w.write_to(route.out, log_time, &msg))
            }
        };
        match written {
            Ok(r) => {
                r?;
                route.last_t = Some(log_time);
                Ok(())
            }
            Err(e) => skips.skip(
                file,
                pos,
                SkipReason::UndecodableMessage,
                format!("{topic} -> {}: {e}", route.out_topic),
            ),
        }
    }

    /// The messages of one `.mcap` file.
    fn mcap_file(
        &mut self,
        file: &Path,
        done: &mut u64,
        total: u64,
        progress: &(dyn Fn(u64, u64) + Sync),
    ) -> Result<u64> {
        let reader = LogReader::open(file)?;
        let mut routes: HashMap<u16, Option<Route>> = HashMap::new();
        let mut index = 0u64;
        reader.for_each(&ReadFilter::default(), |m| {
            index += 1;
            *done += 1;
            if done.is_multiple_of(256) {
                progress(*done, total);
            }
            let ch = m.channel;
            let type_name = ch
                .schema
                .as_ref()
                .map(|s| s.name.as_str())
                .unwrap_or("(no schema)");
            if let Entry::Vacant(slot) = routes.entry(ch.id) {
                let schema = ch.schema.as_ref();
                let text = schema.map(|s| String::from_utf8_lossy(&s.data));
                let topic = BagTopic {
                    name: &ch.topic,
                    type_name,
                    message_encoding: &ch.message_encoding,
                    definition: schema.map(|s| s.encoding.as_str()).zip(text.as_deref()),
                };
                slot.insert(self.route(file, &topic)?);
            }
            let route = routes.get_mut(&ch.id).expect("inserted above");
            self.message(file, index, route, (&ch.topic, type_name), m.log_time, m.data)
        })?;
        Ok(reader.bytes().len() as u64)
    }

    /// The messages of one `.db3` file, in timestamp order (rosbag2 indexes them so).
    fn sqlite_file(
        &mut self,
        file: &Path,
        done: &mut u64,
        progress: &(dyn Fn(u64, u64) + Sync),
    ) -> Result<u64> {
        let db = sqlite::Db3::open(file)?;
        let total = *done + db.message_count()?;
        let mut routes: HashMap<i64, Option<Route>> = HashMap::new();
        let mut index = 0u64;
        db.for_each_message(|topic_id, log_time, data| {
            index += 1;
            *done += 1;
            if done.is_multiple_of(256) {
                progress(*done, total);
            }
            let Some(t) = db.topics.get(&topic_id) else {
                return Err(Error::invalid(
                    file,
                    format!("message {index} (log_time {log_time}): topic_id {topic_id} is not in the topics table"),
                ));
            };
            if let Entry::Vacant(slot) = routes.entry(topic_id) {
                let def = db.definitions.get(&t.type_name).filter(|(enc, text)| enc == "ros2msg" && !text.trim().is_empty());
                let topic = BagTopic {
                    name: &t.name,
                    type_name: &t.type_name,
                    message_encoding: &t.serialization_format,
                    definition: def.map(|(e, d)| (e.as_str(), d.as_str())),
                };
                slot.insert(self.route(file, &topic)?);
            }
            let route = routes.get_mut(&topic_id).expect("inserted above");
            self.message(file, index, route, (&t.name, &t.type_name), log_time, data)
        })?;
        Ok(std::fs::metadata(file).map(|m| m.len()).unwrap_or(0))
    }
}

/// Ingests a ROS 2 bag (MCAP or sqlite3 storage). `topic_map` overrides output topics by source
/// topic.
pub fn ingest_ros2(
    bag: &Path,
    output: &Path,
    topic_map: &BTreeMap<String, String>,
    strict: bool,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<IngestReport> {
    let started = std::time::Instant::now();
    let files = bag_files(bag)?;
    let mut c = Converter {
        topic_map,
        w: LogWriter::create(output)?,
        skips: Skips::new(strict),
        used_topics: HashMap::new(),
        mapping: BTreeMap::new(),
        unknown: BTreeMap::new(),
        png: Vec::new(),
    };
    let mut input_bytes = 0;
    let total: u64 = files
        .iter()
        .filter(|(_, s)| *s == Storage::Mcap)
        .filter_map(|(f, _)| LogReader::open(f).ok())
        .filter_map(|r| {
            r.summary()
                .and_then(|s| s.stats.as_ref())
                .map(|s| s.message_count)
        })
        .sum();
    let mut done = 0u64;
    for (file, storage) in &files {
        input_bytes += match storage {
            Storage::Mcap => c.mcap_file(file, &mut done, total, progress)?,
            Storage::Sqlite3 => c.sqlite_file(file, &mut done, progress)?,
        };
    }
    progress(done, total.max(done));
    let Converter {
        mut w,
        mut skips,
        mapping,
        unknown,
        ..
    } = c;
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
