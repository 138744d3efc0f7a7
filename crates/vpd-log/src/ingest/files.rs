//! Image folders, radar CSV and calibration JSON.

use super::{SkipReason, Skips};
use crate::{Error, LogWriter, Result};
use rayon::prelude::*;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use vpd_msgs::{foxglove as fg, timestamp, topics, vpd};

/// A folder of camera frames (PNG or JPEG). Timestamps come from an index CSV (`file,timestamp_ns`;
/// `index.csv` in the folder unless given) or, without one, from numeric file names and `fps`.
#[derive(Debug, Clone, Default)]
pub struct ImageFolder {
    pub dir: PathBuf,
    pub index: Option<PathBuf>,
    pub fps: Option<f64>,
    /// Time of frame 0 when timestamps come from file names, ns.
    pub start_ns: u64,
    pub frame_id: String,
}

struct Frame {
    path: PathBuf,
    name: String,
    t: Option<u64>,
}

enum Checked {
    Ok {
        data: Vec<u8>,
        format: &'static str,
        width: u32,
        height: u32,
    },
    Bad(SkipReason, String),
}

impl ImageFolder {
    fn frames(&self) -> Result<Vec<Frame>> {
        if !self.dir.is_dir() {
            return Err(Error::invalid(&self.dir, "image folder does not exist"));
        }
        let index = self.index.clone().or_else(|| {
            let p = self.dir.join("index.csv");
            p.is_file().then_some(p)
        });
        if let Some(index) = index {
            let mut rdr = csv_reader(&index, csv::ReaderBuilder::new().trim(csv::Trim::All))?;
            let headers = rdr.headers().map_err(|e| csv_err(&index, e))?.clone();
            let col = |n: &str| {
                headers.iter().position(|h| h == n).ok_or_else(|| {
                    Error::invalid(
                        &index,
                        format!(
                            "line 1: expected columns `file,timestamp_ns`, found `{}`",
                            headers.iter().collect::<Vec<_>>().join(",")
                        ),
                    )
                })
            };
            let (cf, ct) = (col("file")?, col("timestamp_ns")?);
            let mut out = Vec::new();
            for rec in rdr.records() {
                let rec = rec.map_err(|e| csv_err(&index, e))?;
                let line = rec.position().map(|p| p.line()).unwrap_or(0);
                let name = rec.get(cf).unwrap_or("").to_string();
                let t = rec.get(ct).unwrap_or("").parse::<u64>().map_err(|_| {
                    Error::invalid(&index, format!("line {line}: column timestamp_ns: expected an integer of nanoseconds, found `{}`", rec.get(ct).unwrap_or("")))
                })?;
                out.push(Frame {
                    path: self.dir.join(&name),
                    name,
                    t: Some(t),
                });
            }
            return Ok(out);
        }
        let mut out = Vec::new();
        for e in std::fs::read_dir(&self.dir).map_err(|e| Error::io(&self.dir, e))? {
            let p = e.map_err(|e| Error::io(&self.dir, e))?.path();
            let ext = p
                .extension()
                .and_then(|x| x.to_str())
                .map(|x| x.to_ascii_lowercase());
            if !matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) {
                continue;
            }
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            out.push(Frame {
                path: p,
                name,
                t: None,
            });
        }
        let numbered: Vec<Option<u64>> = out
            .iter()
            .map(|f| {
                Path::new(&f.name)
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .and_then(|s| s.parse().ok())
            })
            .collect();
        if numbered.iter().all(Option::is_some) {
            let fps = self.fps.ok_or_else(|| {
                Error::invalid(&self.dir, "frames have numeric names but no --fps was given (or add an index.csv with columns file,timestamp_ns)")
            })?;
            if !(fps > 0.0 && fps.is_finite()) {
                return Err(Error::invalid(
                    &self.dir,
                    format!("--fps must be positive, got {fps}"),
                ));
            }
            for (f, n) in out.iter_mut().zip(&numbered) {
                // Checked: a start near 2^64 ns would otherwise wrap and reorder the frames.
                let offset = (n.unwrap() as f64 * 1e9 / fps).round();
                let t = (offset < u64::MAX as f64)
                    .then(|| self.start_ns.checked_add(offset as u64))
                    .flatten()
                    .ok_or_else(|| {
                        Error::invalid(
                            &self.dir,
                            format!(
                                "frame {}: --start-ns {} plus frame number {} at {fps} fps ({offset} ns) exceeds the largest timestamp, {} ns",
                                f.name,
                                self.start_ns,
                                n.unwrap(),
                                u64::MAX
                            ),
                        )
                    })?;
                f.t = Some(t);
            }
            out.sort_by_key(|f| (f.t, f.name.clone()));
        } else {
            out.sort_by(|a, b| a.name.cmp(&b.name));
        }
        Ok(out)
    }

    /// Checks every frame (format from the bytes, full decode, size) in parallel and writes the
    /// good ones unchanged to /camera/front. Returns the input bytes and the first timestamp.
    pub(super) fn ingest(
        &self,
        w: &mut LogWriter,
        calib: Option<&CalibrationFile>,
        skips: &mut Skips,
        progress: &(dyn Fn(u64, u64) + Sync),
    ) -> Result<(u64, Option<u64>)> {
        let frames = self.frames()?;
        let frame_id = if self.frame_id.is_empty() {
            "camera_front"
        } else {
            &self.frame_id
        };
        let ch = w.channel::<fg::CompressedImage>(topics::CAMERA_FRONT)?;
        let mut expected = calib.map(|c| (c.width, c.height));
        let mut last_t: Option<u64> = None;
        let mut first = None;
        let mut bytes = 0;
        let total = frames.len() as u64;
        let mut done = 0;
        // Bounded batches: decode in parallel, write in order, memory bounded by a batch.
        for batch in frames.chunks(64) {
            let checked: Vec<Checked> = batch.par_iter().map(check_image).collect();
            for (f, c) in batch.iter().zip(checked) {
                done += 1;
                let pos = format!("frame {}", f.name);
                match c {
                    Checked::Bad(reason, detail) => skips.skip(&f.path, pos, reason, detail)?,
                    Checked::Ok {
                        data,
                        format,
                        width,
                        height,
                    } => {
                        bytes += data.len() as u64;
                        match expected {
                            Some((ew, eh)) if (ew, eh) != (width, height) => {
                                skips.skip(
                                    &f.path,
                                    pos,
                                    SkipReason::ImageSizeMismatch,
                                    format!("{width}x{height}, expected {ew}x{eh}"),
                                )?;
                                continue;
                            }
                            None => expected = Some((width, height)),
                            _ => {}
                        }
                        let Some(t) = f.t else {
                            skips.skip(
                                &f.path,
                                pos,
                                SkipReason::MissingTimestamp,
                                "name is not a frame number and no index.csv",
                            )?;
                            continue;
                        };
                        if let Some(prev) = last_t {
                            if t == prev {
                                skips.skip(
                                    &f.path,
                                    pos,
                                    SkipReason::DuplicateTimestamp,
                                    format!("{t} ns again"),
                                )?;
                                continue;
                            }
                            if t < prev {
                                skips.skip(
                                    &f.path,
                                    pos,
                                    SkipReason::NonMonotonicTimestamp,
                                    format!("{t} ns after {prev} ns"),
                                )?;
                                continue;
                            }
                        }
                        last_t = Some(t);
                        first.get_or_insert(t);
                        let msg = fg::CompressedImage {
                            timestamp: Some(timestamp(t)),
                            frame_id: frame_id.to_string(),
                            data,
                            format: format.to_string(),
                        };
                        w.write_to(ch, t, &msg)?;
                    }
                }
            }
            progress(done, total);
        }
        Ok((bytes, first))
    }
}

/// The largest image file ingest reads, bytes (a 4K PNG is a few tens of MB).
const MAX_IMAGE_BYTES: u64 = 256 << 20;

/// Reads a regular file of at most [`MAX_IMAGE_BYTES`]: a path such as /dev/zero, a FIFO or an
/// endless file is refused rather than read without end.
fn read_bounded(path: &Path) -> std::result::Result<Vec<u8>, String> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let meta = file.metadata().map_err(|e| format!("cannot read: {e}"))?;
    if !meta.is_file() {
        return Err("not a regular file".into());
    }
    if meta.len() > MAX_IMAGE_BYTES {
        return Err(format!(
            "{} bytes, more than the {MAX_IMAGE_BYTES} an image may have",
            meta.len()
        ));
    }
    let mut data = Vec::with_capacity(meta.len() as usize);
    file.take(MAX_IMAGE_BYTES + 1)
        .read_to_end(&mut data)
        .map_err(|e| format!("cannot read: {e}"))?;
    if data.len() as u64 > MAX_IMAGE_BYTES {
        return Err(format!("more than the {MAX_IMAGE_BYTES} bytes an image may have"));
    }
    Ok(data)
}

fn check_image(f: &Frame) -> Checked {
    let data = match read_bounded(&f.path) {
        Ok(d) => d,
        Err(e) => return Checked::Bad(SkipReason::UnreadableImage, e),
    };
    let format = match image::guess_format(&data) {
        Ok(image::ImageFormat::Png) => "png",
        Ok(image::ImageFormat::Jpeg) => "jpeg",
        Ok(other) => {
            return Checked::Bad(
                SkipReason::UnreadableImage,
                format!("{other:?} image; expected PNG or JPEG"),
            )
        }
        Err(_) => {
            return Checked::Bad(
                SkipReason::UnreadableImage,
                "neither PNG nor JPEG (unknown magic bytes)".into(),
            )
        }
    };
    // A full decode: a truncated or corrupt file must not reach the log.
    match image::load_from_memory(&data) {
        Ok(img) => Checked::Ok {
            width: img.width(),
            height: img.height(),
            data,
            format,
        },
        Err(e) => Checked::Bad(SkipReason::UnreadableImage, format!("corrupt {format}: {e}")),
    }
}

/// Longest CSV line read (index and radar rows are under 200 bytes): the csv reader holds a whole
/// row in memory, so a file of one endless line would take memory in proportion to the file.
pub const MAX_CSV_LINE: usize = 1 << 20;

/// Fails a read once a line runs past `max` bytes.
struct LineCap<R> {
    inner: R,
    max: usize,
    run: usize,
    line: u64,
}

impl<R: std::io::Read> std::io::Read for LineCap<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        let max = self.max;
        let too_long = |line: u64| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!("line {line} is longer than {max} bytes; expected CSV rows"),
            )
        };
        let mut start = 0;
        for (i, _) in buf[..n].iter().enumerate().filter(|(_, &b)| b == b'\n') {
            if self.run + (i - start) > self.max {
                return Err(too_long(self.line + 1));
            }
            (self.run, self.line, start) = (0, self.line + 1, i + 1);
        }
        self.run += n - start;
        if self.run > self.max {
            return Err(too_long(self.line + 1));
        }
        Ok(n)
    }
}

/// A CSV reader of `path` whose lines are at most [`MAX_CSV_LINE`] bytes.
fn csv_reader(path: &Path, b: &mut csv::ReaderBuilder) -> Result<csv::Reader<LineCap<std::fs::File>>> {
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    Ok(b.from_reader(LineCap {
        inner: f,
        max: MAX_CSV_LINE,
        run: 0,
        line: 0,
    }))
}

fn csv_err(path: &Path, e: csv::Error) -> Error {
    let pos = e
        .position()
        .map(|p| format!("line {}: ", p.line()))
        .unwrap_or_default();
    Error::invalid(path, format!("{pos}{e}"))
}

/// Radar targets as CSV: `timestamp_ns,target_id,range_m,range_rate_mps,azimuth_rad,strength`,
/// one row per target; consecutive rows with the same timestamp form one scan on /radar/front.
pub struct RadarCsv;

impl RadarCsv {
    pub const COLUMNS: [&'static str; 6] = [
        "timestamp_ns",
        "target_id",
        "range_m",
        "range_rate_mps",
        "azimuth_rad",
        "strength",
    ];

    pub(super) fn ingest(path: &Path, w: &mut LogWriter, skips: &mut Skips) -> Result<u64> {
        let bytes = std::fs::metadata(path).map_err(|e| Error::io(path, e))?.len();
        let mut rdr = csv_reader(
            path,
            csv::ReaderBuilder::new().trim(csv::Trim::All).flexible(true),
        )?;
        let headers = rdr.headers().map_err(|e| csv_err(path, e))?.clone();
        let mut cols = [0usize; 6];
        for (i, name) in Self::COLUMNS.iter().enumerate() {
            cols[i] = headers.iter().position(|h| h == *name).ok_or_else(|| {
                Error::invalid(
                    path,
                    format!(
                        "line 1: missing column `{name}`; expected columns {}",
                        Self::COLUMNS.join(",")
                    ),
                )
            })?;
        }
        let ch = w.channel::<vpd::RadarScan>(topics::RADAR_FRONT)?;
        let mut scan: Option<(u64, vpd::RadarScan)> = None;
        let mut last_t: Option<u64> = None;
        let flush = |scan: &mut Option<(u64, vpd::RadarScan)>, w: &mut LogWriter| -> Result<()> {
            if let Some((t, s)) = scan.take() {
                w.write_to(ch, t, &s)?;
            }
            Ok(())
        };
        for rec in rdr.records() {
            let rec = match rec {
                Ok(r) => r,
                // The file itself (unreadable, or a line without end): no row to skip to.
                Err(e) if matches!(e.kind(), csv::ErrorKind::Io(_)) => return Err(csv_err(path, e)),
                Err(e) => {
                    let line = e.position().map(|p| p.line()).unwrap_or(0);
                    skips.skip(path, format!("line {line}"), SkipReason::BadCsvRow, e.to_string())?;
                    continue;
                }
            };
            let line = rec.position().map(|p| p.line()).unwrap_or(0);
            let pos = format!("line {line}");
            let field = |i: usize| rec.get(cols[i]).unwrap_or("");
            let t = match field(0).parse::<u64>() {
                Ok(t) => t,
                Err(_) => {
                    skips.skip(
                        path,
                        pos,
                        SkipReason::BadCsvRow,
                        format!("column timestamp_ns: expected an integer, found `{}`", field(0)),
                    )?;
                    continue;
                }
            };
            let id = match field(1).parse::<u32>() {
                Ok(v) => v,
                Err(_) => {
                    skips.skip(
                        path,
                        pos,
                        SkipReason::BadCsvRow,
                        format!(
                            "column target_id: expected an unsigned integer, found `{}`",
                            field(1)
                        ),
                    )?;
                    continue;
                }
            };
            let mut vals = [0f64; 4];
            let mut bad = None;
            for (k, v) in vals.iter_mut().enumerate() {
                let s = field(2 + k);
                match s.parse::<f64>() {
                    Ok(x) => *v = x,
                    Err(_) => {
                        bad = Some((
                            SkipReason::BadCsvRow,
                            format!("column {}: expected a number, found `{s}`", Self::COLUMNS[2 + k]),
                        ));
                        break;
                    }
                }
            }
            if bad.is_none() {
                if let Some(k) = vals.iter().position(|v| !v.is_finite()) {
                    bad = Some((
                        SkipReason::BadRadarValue,
                        format!("column {} is {}", Self::COLUMNS[2 + k], vals[k]),
                    ));
                } else if vals[0] < 0.0 {
                    bad = Some((
                        SkipReason::BadRadarValue,
                        format!("column range_m is negative ({})", vals[0]),
                    ));
                }
            }
            if let Some((reason, detail)) = bad {
                skips.skip(path, pos, reason, detail)?;
                continue;
            }
            let target = vpd::RadarTarget {
                id,
                range_m: vals[0],
                range_rate_mps: vals[1],
                azimuth_rad: vals[2],
                strength: vals[3],
            };
            match &mut scan {
                Some((st, s)) if *st == t => s.targets.push(target),
                _ => {
                    if let Some(prev) = last_t {
                        if t <= prev {
                            let reason = if t == prev {
                                SkipReason::DuplicateTimestamp
                            } else {
                                SkipReason::NonMonotonicTimestamp
                            };
                            skips.skip(path, pos, reason, format!("{t} ns after a scan at {prev} ns"))?;
                            continue;
                        }
                    }
                    flush(&mut scan, w)?;
                    last_t = Some(t);
                    scan = Some((
                        t,
                        vpd::RadarScan {
                            timestamp: Some(timestamp(t)),
                            frame_id: "radar_front".into(),
                            targets: vec![target],
                            max_range_m: 0.0,
                        },
                    ));
                }
            }
        }
        flush(&mut scan, w)?;
        Ok(bytes)
    }
}

/// Camera calibration as JSON: image size, intrinsics (`fx fy cx cy` or a row-major `K`), the
/// camera's mounting height above the road and pitch (positive looking down).
#[derive(Debug, Clone, Deserialize)]
pub struct CalibrationFile {
    #[serde(skip)]
    pub path: PathBuf,
    pub width: u32,
    pub height: u32,
    #[serde(default)]
    pub fx: Option<f64>,
    #[serde(default)]
    pub fy: Option<f64>,
    #[serde(default)]
    pub cx: Option<f64>,
    #[serde(default)]
    pub cy: Option<f64>,
    #[serde(default, rename = "K")]
    pub k: Option<Vec<f64>>,
    #[serde(default, rename = "D")]
    pub d: Vec<f64>,
    #[serde(default = "plumb_bob")]
    pub distortion_model: String,
    pub camera_height_m: f64,
    #[serde(default)]
    pub pitch_rad: f64,
    /// Forward position of the camera from base_link, metres.
    #[serde(default)]
    pub camera_x_m: f64,
}

fn plumb_bob() -> String {
    "plumb_bob".into()
}

impl CalibrationFile {
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let mut c: CalibrationFile = serde_json::from_str(&text).map_err(|e| {
            Error::invalid(path, format!("line {} column {}: {e}; expected {{\"width\", \"height\", \"fx\", \"fy\", \"cx\", \"cy\" (or \"K\"), \"camera_height_m\", \"pitch_rad\"}}", e.line(), e.column()))
        })?;
        c.path = path.to_path_buf();
        c.intrinsics()?;
        Ok(c)
    }

    /// Row-major 3x3 camera matrix.
    pub fn intrinsics(&self) -> Result<[f64; 9]> {
        if let Some(k) = &self.k {
            return k.as_slice().try_into().map_err(|_| {
                Error::invalid(&self.path, format!("\"K\" has {} values, expected 9", k.len()))
            });
        }
        match (self.fx, self.fy, self.cx, self.cy) {
            (Some(fx), Some(fy), Some(cx), Some(cy)) => Ok([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]),
            _ => Err(Error::invalid(
                &self.path,
                "expected intrinsics as \"fx\", \"fy\", \"cx\", \"cy\" or as \"K\" (9 values)",
            )),
        }
    }

    pub(super) fn write(&self, w: &mut LogWriter, t: u64) -> Result<()> {
        let k = self.intrinsics()?;
        let calib = camera_calibration(
            t,
            "camera_front",
            self.width,
            self.height,
            k,
            &self.d,
            &self.distortion_model,
        );
        w.write(topics::CAMERA_CALIBRATION, t, &calib)?;
        w.write(
            topics::TF,
            t,
            &camera_mount(
                t,
                "camera_front",
                self.camera_x_m,
                self.camera_height_m,
                self.pitch_rad,
            ),
        )?;
        Ok(())
    }
}

/// A Foxglove calibration with P = K | 0 and identity R.
pub fn camera_calibration(
    t: u64,
    frame_id: &str,
    width: u32,
    height: u32,
    k: [f64; 9],
    d: &[f64],
    model: &str,
) -> fg::CameraCalibration {
    fg::CameraCalibration {
        timestamp: Some(timestamp(t)),
        frame_id: frame_id.to_string(),
        width,
        height,
        distortion_model: model.to_string(),
        d: d.to_vec(),
        k: k.to_vec(),
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
        ],
    }
}

/// The transform base_link -> camera optical frame (z forward, x right, y down, as Foxglove and
/// ROS expect) for a camera `x` m ahead and `height` m above base_link, pitched down by `pitch`.
pub fn camera_mount(t: u64, frame_id: &str, x: f64, height: f64, pitch: f64) -> fg::FrameTransforms {
    // Columns of R are the optical axes in base_link (x fwd, y left, z up): x_o = -y, y_o = -z,
    // z_o = x; then the pitch, a rotation about base_link's y axis.
    let (s, c) = pitch.sin_cos();
    let r_opt = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
    let ry = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| ry[i][k] * r_opt[k][j]).sum();
        }
    }
    let q = quaternion(&r);
    fg::FrameTransforms {
        transforms: vec![fg::FrameTransform {
            timestamp: Some(timestamp(t)),
            parent_frame_id: "base_link".into(),
            child_frame_id: frame_id.to_string(),
            translation: Some(fg::Vector3 { x, y: 0.0, z: height }),
            rotation: Some(fg::Quaternion {
                x: q[0],
                y: q[1],
                z: q[2],
                w: q[3],
            }),
        }],
    }
}

/// Rotation matrix to quaternion [x, y, z, w] (Shepperd's method, stable for all rotations).
fn quaternion(r: &[[f64; 3]; 3]) -> [f64; 4] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
            0.25 * s,
        ]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[2][1] - r[1][2]) / s,
        ]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
            (r[0][2] - r[2][0]) / s,
        ]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
            (r[1][0] - r[0][1]) / s,
        ]
    };
    if q[3] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_mount_points_the_optical_axis_forward_and_down() {
        let tf = camera_mount(0, "c", 0.0, 1.2, 0.1);
        let q = tf.transforms[0].rotation.unwrap();
        // Rotate optical z (0,0,1) by q: v' = v + 2w(q x v) + 2 q x (q x v).
        let (x, y, z, w) = (q.x, q.y, q.z, q.w);
        let v = [0.0, 0.0, 1.0];
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ]
        };
        let qv = [x, y, z];
        let t = cross(qv, v);
        let t2 = cross(qv, t);
        let out: Vec<f64> = (0..3).map(|i| v[i] + 2.0 * w * t[i] + 2.0 * t2[i]).collect();
        assert!(
            (out[0] - 0.1f64.cos()).abs() < 1e-12
                && out[1].abs() < 1e-12
                && (out[2] + 0.1f64.sin()).abs() < 1e-12,
            "{out:?}"
        );
    }
}
