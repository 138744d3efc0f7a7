//! vpd-dataset owns `vpd dataset export`: it turns synthetic (or any ground-truth-carrying) vpd logs
//! into the training folder that `training/` reads. Each camera frame that has a ground truth and a
//! lane mask at the same log time becomes `images/NNNNNN.png` (RGB) and `masks/NNNNNN.png` (mono8,
//! 255 on the ego-lane lines), with its heading, offset, curvature, road type and boxes in
//! `manifest.json`. The split into train and test is by track, never by frame, so the test frames
//! come from roads the model has not seen (the paper's protocol). The folder is built beside the
//! target and renamed into place when complete.

use rayon::prelude::*;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::io::BufWriter;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use vpd_log::{LogReader, ReadFilter};
use vpd_msgs::foxglove::{CompressedImage, RawImage};
use vpd_msgs::topics;
use vpd_msgs::vpd::{Boxes2D, GroundTruth, RoadType};
use vpd_msgs::Schema;

/// Version of the folder layout written to `manifest.json`.
pub const FORMAT_VERSION: u32 = 1;
/// Road types in the order of MTUNet's pose head (`road_type` index 0, 1, 2).
pub const ROAD_TYPES: [&str; 3] = ["left", "straight", "right"];

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Log(#[from] vpd_log::Error),
    #[error("{path}: frame at log_time {log_time}: {message}")]
    Frame {
        path: PathBuf,
        log_time: u64,
        message: String,
    },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{0}")]
    Split(String),
    #[error("output {0} exists: choose another --out or pass --force to replace it")]
    OutputExists(PathBuf),
    #[error("{path}: no usable frames: expected {camera} with {gt} and {mask} at the same log times")]
    NoFrames {
        path: PathBuf,
        camera: &'static str,
        gt: &'static str,
        mask: &'static str,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

fn io(path: &Path, source: std::io::Error) -> Error {
    Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// How to export.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// Tracks that go to the test split. Empty: choose whole tracks holding about `test_fraction`
    /// of the frames (at least one track), deterministically.
    pub test_tracks: Vec<String>,
    pub test_fraction: f64,
    /// Keep every n-th usable frame of each log (consecutive frames are near duplicates).
    pub every: usize,
    /// Replace an existing output folder.
    pub force: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            test_tracks: Vec::new(),
            test_fraction: 0.1,
            every: 1,
            force: false,
        }
    }
}

/// One frame of the manifest.
#[derive(Debug, Clone, Serialize)]
pub struct FrameRecord {
    pub id: u64,
    pub split: &'static str,
    pub log: usize,
    pub log_time: u64,
    pub track: String,
    pub image: String,
    pub lane_mask: String,
    pub s_m: f64,
    pub heading_rad: f64,
    pub offset_m: f64,
    pub curvature_0: f64,
    pub curvature_10: f64,
    /// Index into [`ROAD_TYPES`], or -1 when the log says UNKNOWN.
    pub road_type: i32,
    pub lead_present: bool,
    pub lead_distance_m: f64,
    /// `[x, y, w, h, class_id]`: left, top, width, height in pixels of the image.
    pub boxes: Vec<[f64; 5]>,
}

#[derive(Debug, Clone, Serialize)]
pub struct LogRecord {
    pub path: String,
    pub tracks: Vec<String>,
    pub frames: u64,
    pub has_boxes: bool,
    /// Camera frames without a ground truth or lane mask at the same log time.
    pub skipped_incomplete: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SplitRecord {
    pub tracks: Vec<String>,
    pub frames: u64,
    pub boxes: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Manifest {
    pub format: &'static str,
    pub version: u32,
    pub image_width: u32,
    pub image_height: u32,
    pub road_types: [&'static str; 3],
    pub classes: BTreeMap<u32, String>,
    pub every: usize,
    pub splits: BTreeMap<&'static str, SplitRecord>,
    pub logs: Vec<LogRecord>,
    pub frames: Vec<FrameRecord>,
}

/// What an export wrote.
#[derive(Debug, Clone, Serialize)]
pub struct ExportSummary {
    pub out: PathBuf,
    pub train_frames: u64,
    pub test_frames: u64,
    pub train_tracks: Vec<String>,
    pub test_tracks: Vec<String>,
    pub boxes: u64,
    pub skipped_incomplete: u64,
}

/// Map `vpd.RoadType` to the pose head's index (left 0, straight 1, right 2; unknown -1).
pub fn road_type_index(rt: i32) -> i32 {
    match RoadType::try_from(rt) {
        Ok(RoadType::Left) => 0,
        Ok(RoadType::Straight) => 1,
        Ok(RoadType::Right) => 2,
        _ => -1,
    }
}

/// Choose the test tracks: the given ones (each must exist), or whole tracks, in a fixed order,
/// until about `fraction` of the frames are in test. Needs at least two tracks.
pub fn choose_split(
    counts: &BTreeMap<String, u64>,
    given: &[String],
    fraction: f64,
) -> Result<BTreeSet<String>> {
    if counts.len() < 2 {
        return Err(Error::Split(format!(
            "the split is by track and the logs hold {} track(s) ({}): export logs of at least two tracks",
            counts.len(),
            counts.keys().cloned().collect::<Vec<_>>().join(", ")
        )));
    }
    if !given.is_empty() {
        let mut out = BTreeSet::new();
        for t in given {
            if !counts.contains_key(t) {
                return Err(Error::Split(format!(
                    "test track {t:?} is in none of the logs (tracks: {})",
                    counts.keys().cloned().collect::<Vec<_>>().join(", ")
                )));
            }
            out.insert(t.clone());
        }
        if out.len() == counts.len() {
            return Err(Error::Split(
                "every track is a test track: nothing is left to train on".into(),
            ));
        }
        return Ok(out);
    }
    if !(0.0..1.0).contains(&fraction) {
        return Err(Error::Split(format!(
            "test fraction {fraction} must be in [0, 1)"
        )));
    }
    let total: u64 = counts.values().sum();
    // A fixed pseudo-random order of the names (FNV-1a), so the choice does not favour a prefix.
    let mut order: Vec<(&String, u64)> = counts.iter().map(|(t, &n)| (t, n)).collect();
    order.sort_by_key(|(t, _)| (fnv1a(t.as_bytes()), (*t).clone()));
    let mut out = BTreeSet::new();
    let mut n = 0u64;
    for (t, c) in order {
        if out.len() + 1 == counts.len() {
            break;
        }
        if !out.is_empty() && (n as f64) >= fraction * total as f64 {
            break;
        }
        // Skip a track that would overshoot by far when a smaller one may fit later.
        if !out.is_empty() && (n + c) as f64 > 2.0 * fraction * total as f64 {
            continue;
        }
        out.insert(t.clone());
        n += c;
    }
    Ok(out)
}

fn fnv1a(b: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for &x in b {
        h ^= x as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

#[derive(Default)]
struct Pending {
    image: Option<CompressedImage>,
    gt: Option<GroundTruth>,
    mask: Option<RawImage>,
    boxes: Option<Boxes2D>,
}

struct Job {
    id: u64,
    log_time: u64,
    image: CompressedImage,
    mask: RawImage,
}

fn decode<M: Schema>(path: &Path, log_time: u64, data: &[u8]) -> Result<M> {
    M::decode(data).map_err(|e| Error::Frame {
        path: path.to_path_buf(),
        log_time,
        message: format!("expected a {} message: {e}", M::NAME),
    })
}

/// Decode a camera frame to RGB8.
pub fn decode_camera(img: &CompressedImage) -> Result<image::RgbImage, String> {
    let fmt = match img.format.to_ascii_lowercase().as_str() {
        "jpeg" | "jpg" => image::ImageFormat::Jpeg,
        "png" => image::ImageFormat::Png,
        other => image::guess_format(&img.data)
            .map_err(|_| format!("camera format {other:?} is neither jpeg nor png"))?,
    };
    image::load_from_memory_with_format(&img.data, fmt)
        .map(|d| d.to_rgb8())
        .map_err(|e| format!("camera image does not decode as {fmt:?}: {e}"))
}

/// A mono8 RawImage as a gray image, honouring `step`.
pub fn decode_mask(m: &RawImage) -> Result<image::GrayImage, String> {
    if !matches!(m.encoding.as_str(), "mono8" | "8UC1") {
        return Err(format!("lane mask encoding {:?}, expected mono8", m.encoding));
    }
    let (w, h) = (m.width as usize, m.height as usize);
    let step = if m.step == 0 { w } else { m.step as usize };
    if step < w || m.data.len() < step * h.saturating_sub(1) + w * (h > 0) as usize {
        return Err(format!(
            "lane mask {w}x{h} step {step} has {} bytes",
            m.data.len()
        ));
    }
    let mut out = image::GrayImage::new(w as u32, h as u32);
    for y in 0..h {
        out.as_mut()[y * w..(y + 1) * w].copy_from_slice(&m.data[y * step..y * step + w]);
    }
    Ok(out)
}

fn write_png(path: &Path, data: &[u8], w: u32, h: u32, color: image::ExtendedColorType) -> Result<()> {
    use image::ImageEncoder;
    let f = fs::File::create(path).map_err(|e| io(path, e))?;
    let enc = image::codecs::png::PngEncoder::new_with_quality(
        BufWriter::new(f),
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    );
    enc.write_image(data, w, h, color)
        .map_err(|e| io(path, std::io::Error::other(e.to_string())))
}

/// Removes the partial folder unless the export completed.
struct TempDir {
    path: PathBuf,
    keep: bool,
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if !self.keep {
            let _ = fs::remove_dir_all(&self.path);
        }
    }
}

/// Export `logs` into the folder `out` (see the crate documentation). `progress` is called with
/// the number of camera frames handled so far, against the total returned by [`count_frames`].
pub fn export(
    logs: &[PathBuf],
    out: &Path,
    opts: &ExportOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<ExportSummary> {
    if out.exists() && !opts.force {
        return Err(Error::OutputExists(out.to_path_buf()));
    }
    let every = opts.every.max(1);
    let readers: Vec<LogReader> = logs.iter().map(LogReader::open).collect::<Result<_, _>>()?;

    // Pass 1: tracks and frame counts from the ground truth alone, to split by track.
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    for r in &readers {
        r.for_each_decoded::<GroundTruth, _>(&ReadFilter::topic(topics::GROUND_TRUTH_STATE), |_, gt| {
            *counts.entry(gt.track).or_default() += 1;
            Ok(())
        })?;
    }
    let test = choose_split(&counts, &opts.test_tracks, opts.test_fraction)?;

    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
    let name = out
        .file_name()
        .ok_or_else(|| Error::Split(format!("--out {} has no folder name", out.display())))?;
    let tmp = TempDir {
        path: parent.join(format!(
            ".{}.partial-{}",
            name.to_string_lossy(),
            std::process::id()
        )),
        keep: false,
    };
    let _ = fs::remove_dir_all(&tmp.path);
    for sub in ["images", "masks"] {
        let p = tmp.path.join(sub);
        fs::create_dir_all(&p).map_err(|e| io(&p, e))?;
    }

    let mut frames: Vec<FrameRecord> = Vec::new();
    let mut log_records = Vec::new();
    let mut classes: BTreeMap<u32, String> = BTreeMap::new();
    let mut size: Option<(u32, u32)> = None;
    let mut next_id = 0u64;
    let mut handled = 0u64;
    let wanted = [
        topics::CAMERA_FRONT,
        topics::GROUND_TRUTH_STATE,
        topics::GROUND_TRUTH_LANE_MASK,
        topics::GROUND_TRUTH_BOXES,
    ];
    for (li, r) in readers.iter().enumerate() {
        let path = r.path().to_path_buf();
        let has_boxes = r.topics()?.iter().any(|(t, _)| t == topics::GROUND_TRUTH_BOXES);
        let mut pending: BTreeMap<u64, Pending> = BTreeMap::new();
        let mut jobs: Vec<Job> = Vec::new();
        let mut usable = 0u64;
        let mut skipped = 0u64;
        let mut log_frames = 0u64;
        let mut tracks = BTreeSet::new();

        // Completed frames (all messages at earlier log times have arrived) become jobs.
        let mut flush = |pending: &mut BTreeMap<u64, Pending>,
                         before: Option<u64>,
                         jobs: &mut Vec<Job>,
                         frames: &mut Vec<FrameRecord>| {
            let keys: Vec<u64> = pending
                .keys()
                .copied()
                .take_while(|&t| before.is_none_or(|b| t < b))
                .collect();
            for t in keys {
                let p = pending.remove(&t).expect("key listed");
                let Some(image) = p.image else { continue };
                let (Some(gt), Some(mask)) = (p.gt, p.mask) else {
                    skipped += 1;
                    continue;
                };
                usable += 1;
                if !(usable - 1).is_multiple_of(every as u64) {
                    continue;
                }
                let split = if test.contains(&gt.track) { "test" } else { "train" };
                let id = next_id;
                next_id += 1;
                let boxes: Vec<[f64; 5]> = p
                    .boxes
                    .map(|b| {
                        b.boxes
                            .iter()
                            .map(|x| {
                                if !x.class_name.is_empty() {
                                    classes.entry(x.class_id).or_insert_with(|| x.class_name.clone());
                                }
                                [x.x, x.y, x.w, x.h, x.class_id as f64]
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                tracks.insert(gt.track.clone());
                frames.push(FrameRecord {
                    id,
                    split,
                    log: li,
                    log_time: t,
                    track: gt.track.clone(),
                    image: format!("images/{id:06}.png"),
                    lane_mask: format!("masks/{id:06}.png"),
                    s_m: gt.s_m,
                    heading_rad: gt.heading_rad,
                    offset_m: gt.offset_m,
                    curvature_0: gt.curvature_0,
                    curvature_10: gt.curvature_10,
                    road_type: road_type_index(gt.road_type),
                    lead_present: gt.lead_present,
                    lead_distance_m: gt.lead_distance_m,
                    boxes,
                });
                log_frames += 1;
                jobs.push(Job {
                    id,
                    log_time: t,
                    image,
                    mask,
                });
            }
        };

        let run_jobs = |jobs: &mut Vec<Job>, size: &mut Option<(u32, u32)>| -> Result<()> {
            let dims: Vec<(u32, u32)> = jobs
                .par_iter()
                .map(|j| -> Result<(u32, u32)> {
                    let fr = |message: String| Error::Frame {
                        path: path.clone(),
                        log_time: j.log_time,
                        message,
                    };
                    let rgb = decode_camera(&j.image).map_err(fr)?;
                    let mask = decode_mask(&j.mask).map_err(fr)?;
                    if rgb.dimensions() != mask.dimensions() {
                        return Err(fr(format!(
                            "camera image is {}x{} but the lane mask is {}x{}",
                            rgb.width(),
                            rgb.height(),
                            mask.width(),
                            mask.height()
                        )));
                    }
                    let (w, h) = rgb.dimensions();
                    write_png(
                        &tmp.path.join(format!("images/{:06}.png", j.id)),
                        rgb.as_raw(),
                        w,
                        h,
                        image::ExtendedColorType::Rgb8,
                    )?;
                    write_png(
                        &tmp.path.join(format!("masks/{:06}.png", j.id)),
                        mask.as_raw(),
                        w,
                        h,
                        image::ExtendedColorType::L8,
                    )?;
                    Ok((w, h))
                })
                // In frame order, so that the error reported is the first bad frame's: a parallel
                // collect into Result stops at whichever error a worker meets first.
                .collect::<Vec<Result<_>>>()
                .into_iter()
                .collect::<Result<_>>()?;
            for (d, j) in dims.iter().zip(jobs.iter()) {
                match size {
                    None => *size = Some(*d),
                    Some(s) if s != d => {
                        return Err(Error::Frame {
                            path: path.clone(),
                            log_time: j.log_time,
                            message: format!("image is {}x{}, earlier frames were {}x{}", d.0, d.1, s.0, s.1),
                        })
                    }
                    _ => {}
                }
            }
            jobs.clear();
            Ok(())
        };

        let flow = r.visit(&ReadFilter::topics(wanted), |m| {
            let t = m.log_time;
            if pending.keys().next().is_some_and(|&first| first < t) {
                flush(&mut pending, Some(t), &mut jobs, &mut frames);
            }
            let p = pending.entry(t).or_default();
            let res = match m.topic() {
                topics::CAMERA_FRONT => decode::<CompressedImage>(&path, t, m.data).map(|x| {
                    p.image = Some(x);
                    handled += 1;
                }),
                topics::GROUND_TRUTH_STATE => decode::<GroundTruth>(&path, t, m.data).map(|x| p.gt = Some(x)),
                topics::GROUND_TRUTH_LANE_MASK => {
                    decode::<RawImage>(&path, t, m.data).map(|x| p.mask = Some(x))
                }
                topics::GROUND_TRUTH_BOXES => decode::<Boxes2D>(&path, t, m.data).map(|x| p.boxes = Some(x)),
                _ => Ok(()),
            };
            let res = res.and_then(|_| {
                if jobs.len() >= 64 {
                    run_jobs(&mut jobs, &mut size)
                } else {
                    Ok(())
                }
            });
            if let Err(e) = res {
                return ControlFlow::Break(e);
            }
            progress(handled);
            ControlFlow::Continue(())
        })?;
        if let ControlFlow::Break(e) = flow {
            return Err(e);
        }
        flush(&mut pending, None, &mut jobs, &mut frames);
        run_jobs(&mut jobs, &mut size)?;
        progress(handled);
        if log_frames == 0 {
            return Err(Error::NoFrames {
                path,
                camera: topics::CAMERA_FRONT,
                gt: topics::GROUND_TRUTH_STATE,
                mask: topics::GROUND_TRUTH_LANE_MASK,
            });
        }
        log_records.push(LogRecord {
            path: path.display().to_string(),
            tracks: tracks.into_iter().collect(),
            frames: log_frames,
            has_boxes,
            skipped_incomplete: skipped,
        });
    }

    let mut splits = BTreeMap::new();
    for split in ["train", "test"] {
        let fs_: Vec<&FrameRecord> = frames.iter().filter(|f| f.split == split).collect();
        let tracks: BTreeSet<String> = fs_.iter().map(|f| f.track.clone()).collect();
        splits.insert(
            split,
            SplitRecord {
                tracks: tracks.into_iter().collect(),
                frames: fs_.len() as u64,
                boxes: fs_.iter().map(|f| f.boxes.len() as u64).sum(),
            },
        );
    }
    let (w, h) = size.unwrap_or((0, 0));
    let manifest = Manifest {
        format: "vpd-dataset",
        version: FORMAT_VERSION,
        image_width: w,
        image_height: h,
        road_types: ROAD_TYPES,
        classes,
        every,
        splits,
        logs: log_records,
        frames,
    };
    let mpath = tmp.path.join("manifest.json");
    let f = fs::File::create(&mpath).map_err(|e| io(&mpath, e))?;
    serde_json::to_writer(BufWriter::new(f), &manifest).map_err(|e| io(&mpath, e.into()))?;

    let mut tmp = tmp;
    if out.exists() {
        let old = parent.join(format!(".{}.old-{}", name.to_string_lossy(), std::process::id()));
        fs::rename(out, &old).map_err(|e| io(out, e))?;
        fs::rename(&tmp.path, out).map_err(|e| io(out, e))?;
        tmp.keep = true;
        fs::remove_dir_all(&old).map_err(|e| io(&old, e))?;
    } else {
        fs::rename(&tmp.path, out).map_err(|e| io(out, e))?;
        tmp.keep = true;
    }
    let s = &manifest.splits;
    Ok(ExportSummary {
        out: out.to_path_buf(),
        train_frames: s["train"].frames,
        test_frames: s["test"].frames,
        train_tracks: s["train"].tracks.clone(),
        test_tracks: s["test"].tracks.clone(),
        boxes: s["train"].boxes + s["test"].boxes,
        skipped_incomplete: manifest.logs.iter().map(|l| l.skipped_incomplete).sum(),
    })
}

/// Camera frames in `logs` (for a progress bar).
pub fn count_frames(logs: &[PathBuf]) -> Result<u64> {
    let mut n = 0;
    for p in logs {
        n += LogReader::open(p)?.count(topics::CAMERA_FRONT)?;
    }
    Ok(n)
}

#[cfg(test)]
mod tests;
