//! Between the store and the annotation formats: `vpd label export` and
//! `vpd label import-annotations`.

use crate::formats::{self, Dataset, DsBox, DsImage, Format};
use crate::logs::{canonical, export_name, probe, sha256_hex, ImageSource};
use crate::store::{BoxSet, Image, LabelBox, NewBox, Source, Store};
use crate::{Error, Result};
use serde_json::json;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

/// The images a box set is about: for the reviewed labels, the frames a person reviewed (or
/// drew on); for any other set, every image.
pub fn images_for(store: &Store, set: BoxSet) -> Result<Vec<Image>> {
    let all = store.images()?;
    if set != BoxSet::Reviewed {
        return Ok(all);
    }
    let with: HashSet<i64> = store
        .box_set(BoxSet::Reviewed)?
        .iter()
        .map(|b| b.image_id)
        .collect();
    Ok(all
        .into_iter()
        .filter(|i| i.reviewed || with.contains(&i.id))
        .collect())
}

/// Class names ordered by class id (the store's label map).
pub fn labels(store: &Store) -> Result<Vec<String>> {
    let mut out: Vec<String> = Vec::new();
    for (_, n) in store.classes()? {
        if !out.contains(&n) {
            out.push(n);
        }
    }
    Ok(out)
}

/// How an export splits its images into train and val.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Split {
    /// Share of the images in val, in [0, 1].
    pub val_fraction: f64,
    pub by: SplitBy,
    /// The same seed and store give the same split; a frame keeps its subset when others are added
    /// (its place in the order is a hash of the seed and the frame, not a shuffle).
    pub seed: u64,
}

impl Default for Split {
    fn default() -> Self {
        Split {
            val_fraction: 0.2,
            by: SplitBy::Frame,
            seed: 0,
        }
    }
}

/// What a split keeps together.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SplitBy {
    /// Any frame may go either way (neighbouring frames of one log then sit on both sides).
    Frame,
    /// Every frame of a log goes to the same subset (an image file: every image of its folder).
    Log,
}

fn rank(seed: u64, key: &str) -> String {
    sha256_hex(format!("{seed}:{key}").as_bytes())
}

/// For each image, whether it goes to val.
pub fn split_images(images: &[Image], split: &Split) -> Result<Vec<bool>> {
    let f = split.val_fraction;
    if !(0.0..=1.0).contains(&f) {
        return Err(Error::Usage(format!(
            "val fraction {f}: expected a number in [0, 1]"
        )));
    }
    let n = images.len();
    let target = (n as f64 * f).round() as usize;
    let mut val = vec![false; n];
    match split.by {
        SplitBy::Frame => {
            let key = |im: &Image| {
                if im.sha256.is_empty() {
                    format!("{}\0{}\0{}", im.log, im.topic, im.log_time)
                } else {
                    im.sha256.clone()
                }
            };
            let mut order: Vec<(String, usize)> = images
                .iter()
                .enumerate()
                .map(|(i, im)| (rank(split.seed, &key(im)), i))
                .collect();
            order.sort();
            for (_, i) in order.into_iter().take(target) {
                val[i] = true;
            }
        }
        SplitBy::Log => {
            let group = |im: &Image| {
                let p = Path::new(&im.log);
                let g = if im.topic.is_empty() {
                    p.parent().unwrap_or(p)
                } else {
                    p
                };
                // The log's name, not its folder: the split is the same on another machine.
                g.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            };
            let mut groups: BTreeMap<String, Vec<usize>> = BTreeMap::new();
            for (i, im) in images.iter().enumerate() {
                groups.entry(group(im)).or_default().push(i);
            }
            let mut order: Vec<(String, Vec<usize>)> = groups
                .into_iter()
                .map(|(g, v)| (rank(split.seed, &g), v))
                .collect();
            order.sort();
            let mut count = 0usize;
            for (_, members) in order {
                let with = count + members.len();
                if with.abs_diff(target) < count.abs_diff(target) {
                    count = with;
                    for i in members {
                        val[i] = true;
                    }
                }
            }
        }
    }
    Ok(val)
}

#[allow(clippy::too_many_arguments)]
fn to_dataset(
    store: &Store,
    images: &[Image],
    boxes: &[LabelBox],
    labels: &[String],
    with_data: bool,
    scores: bool,
    val: &[bool],
) -> Result<Dataset> {
    let mut by_image: HashMap<i64, Vec<&LabelBox>> = HashMap::new();
    for b in boxes {
        by_image.entry(b.image_id).or_default().push(b);
    }
    let mut src = ImageSource::new();
    let mut ds = Dataset {
        labels: labels.to_vec(),
        images: Vec::new(),
        subsets: vec!["train".into(), "val".into()],
    };
    // Two logs of one name (run1/log.mcap, run2/log.mcap) would give their frames one file name:
    // the second gets its log's path hash in its name instead of overwriting the first's image.
    let mut names: HashSet<String> = HashSet::new();
    for (im, &is_val) in images.iter().zip(val) {
        let mut file = export_name(im);
        if !names.insert(file.clone()) {
            let (stem, ext) = file.rsplit_once('.').unwrap_or((&file, "png"));
            file = format!("{stem}_{}.{ext}", &sha256_hex(im.log.as_bytes())[..8]);
            names.insert(file.clone());
        }
        let data = if with_data { Some(src.bytes(im)?.0) } else { None };
        let mut extra = BTreeMap::new();
        extra.insert("sha256".to_string(), json!(im.sha256));
        if !im.topic.is_empty() {
            extra.insert("vpd_log".to_string(), json!(im.log));
            extra.insert("vpd_topic".to_string(), json!(im.topic));
            extra.insert("vpd_log_time".to_string(), json!(im.log_time));
        }
        ds.images.push(DsImage {
            id: im.id,
            file,
            subset: if is_val { "val" } else { "train" }.into(),
            path: None,
            data,
            width: im.width,
            height: im.height,
            boxes: by_image
                .get(&im.id)
                .map(|v| {
                    v.iter()
                        .map(|b| DsBox {
                            id: b.id,
                            x: b.x,
                            y: b.y,
                            w: b.w,
                            h: b.h,
                            label: b.class_name.clone(),
                            // A label's score only says something for the model's boxes.
                            score: (scores || b.source == Source::Model).then_some(b.score),
                            occluded: b.occluded,
                            truncated: b.truncated,
                            source: Some(b.source),
                        })
                        .collect()
                })
                .unwrap_or_default(),
            extra,
        });
    }
    let _ = store;
    Ok(ds)
}

/// Writes each image's encoded bytes to its target path, reading every log once.
fn write_image_files(images: &[(&Image, PathBuf)]) -> Result<()> {
    let mut by_log: BTreeMap<(&str, &str), HashMap<u64, PathBuf>> = BTreeMap::new();
    for (im, target) in images {
        if let Some(d) = target.parent() {
            std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
        }
        if im.topic.is_empty() {
            std::fs::copy(&im.log, target).map_err(|e| Error::io(&im.log, e))?;
        } else {
            by_log
                .entry((im.log.as_str(), im.topic.as_str()))
                .or_default()
                .insert(im.log_time, target.clone());
        }
    }
    for ((log, topic), want) in by_log {
        let r = vpd_log::LogReader::open(log)?;
        let mut err: Option<Error> = None;
        let mut found = 0usize;
        r.for_each_decoded::<vpd_msgs::foxglove::CompressedImage, _>(
            &vpd_log::ReadFilter::topic(topic),
            |t, m| {
                if err.is_none() {
                    if let Some(p) = want.get(&t) {
                        match std::fs::write(p, &m.data) {
                            Ok(()) => found += 1,
                            Err(e) => err = Some(Error::io(p.clone(), e)),
                        }
                    }
                }
                Ok(())
            },
        )?;
        if let Some(e) = err {
            return Err(e);
        }
        if found < want.len() {
            return Err(Error::NotFound(format!(
                "{log}: {} frames of {topic} the store names are not in the log",
                want.len() - found
            )));
        }
    }
    Ok(())
}

/// What an export wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExportReport {
    pub dir: PathBuf,
    pub images: usize,
    pub boxes: usize,
    pub predictions: Option<usize>,
    /// Images in train and in val (CVAT: all in train, one task).
    pub train: usize,
    pub val: usize,
}

/// What `export` writes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExportOptions {
    /// Which boxes are the labels.
    pub boxes: BoxSet,
    /// COCO only: also a results file of this set per subset (predictions_<subset>.json).
    pub predictions: Option<BoxSet>,
    pub split: Split,
    /// Replace a non-empty `out`.
    pub force: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            boxes: BoxSet::Reviewed,
            predictions: None,
            split: Split::default(),
            force: false,
        }
    }
}

/// Writes the boxes of `opt.boxes` in `format` to the folder `out`, with the images beside the
/// labels, split into train and val. The folder is built beside `out` and renamed into place; an
/// existing non-empty `out` is replaced only with `force`.
pub fn export(store: &Store, format: Format, out: &Path, opt: &ExportOptions) -> Result<ExportReport> {
    let (set, predictions, force) = (opt.boxes, opt.predictions, opt.force);
    if predictions.is_some() && format != Format::Coco {
        return Err(Error::Usage(
            "--predictions is for --format coco (a COCO results file)".into(),
        ));
    }
    if out.exists() {
        let empty = out.is_dir()
            && std::fs::read_dir(out)
                .map_err(|e| Error::io(out, e))?
                .next()
                .is_none();
        if !empty && !force {
            return Err(Error::Usage(format!(
                "{} exists and is not empty (--force replaces it)",
                out.display()
            )));
        }
    }
    let images = images_for(store, set)?;
    let keep: HashSet<i64> = images.iter().map(|i| i.id).collect();
    let boxes: Vec<LabelBox> = store
        .box_set(set)?
        .into_iter()
        .filter(|b| keep.contains(&b.image_id))
        .collect();
    let labels = labels(store)?;
    let val = if format.has_subsets() {
        split_images(&images, &opt.split)?
    } else {
        vec![false; images.len()]
    };
    // Images are written after the labels, one pass per log, not kept in memory.
    let ds = to_dataset(store, &images, &boxes, &labels, false, false, &val)?;
    let pred = match predictions {
        Some(p) => {
            let pb: Vec<LabelBox> = store
                .box_set(p)?
                .into_iter()
                .filter(|b| keep.contains(&b.image_id))
                .collect();
            Some((
                pb.len(),
                to_dataset(store, &images, &pb, &labels, false, true, &val)?,
            ))
        }
        None => None,
    };
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !parent.is_dir() {
        return Err(Error::NotFound(format!(
            "output folder {} does not exist",
            parent.display()
        )));
    }
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "export".into());
    let final_dir = std::fs::canonicalize(parent)
        .map_err(|e| Error::io(parent, e))?
        .join(&name);
    let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let targets: Vec<(&Image, PathBuf)> = images
        .iter()
        .zip(&ds.images)
        .map(|(im, d)| (im, tmp.join(formats::image_rel_path(format, d))))
        .collect();
    let written = formats::write(format, &ds, &tmp, &final_dir, pred.as_ref().map(|p| &p.1))
        .and_then(|_| write_image_files(&targets));
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if out.exists() {
        let old = parent.join(format!(".{name}.old-{}", std::process::id()));
        std::fs::rename(out, &old).map_err(|e| Error::io(out, e))?;
        std::fs::rename(&tmp, out).map_err(|e| Error::io(out, e))?;
        let _ = if old.is_dir() {
            std::fs::remove_dir_all(&old)
        } else {
            std::fs::remove_file(&old)
        };
    } else {
        std::fs::rename(&tmp, out).map_err(|e| Error::io(out, e))?;
    }
    Ok(ExportReport {
        dir: out.to_path_buf(),
        images: ds.images.len(),
        boxes: boxes.len(),
        predictions: pred.map(|p| p.0),
        train: val.iter().filter(|v| !**v).count(),
        val: val.iter().filter(|v| **v).count(),
    })
}

/// What an import of annotations did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct AnnotationImportReport {
    pub images: usize,
    /// Images matched to a frame already in the store (same sha256).
    pub matched_frames: usize,
    pub new_images: usize,
    pub boxes: usize,
    /// Images whose boxes from the same annotation file were imported before.
    pub already_imported: usize,
    pub missing_image_files: usize,
}

/// Imports annotations in `format` from `path` into the store. `source` None: labels, reviewed,
/// each box of the source its file records (COCO attributes, CVAT `source`), else a person's;
/// `Some(person)`: a person's, reviewed; `Some(model | ground-truth)`: that source's boxes, to be
/// reviewed. An image whose file has the sha256 of a stored log frame is that frame; any other
/// becomes a file image. Boxes of an annotation file already imported onto an image are skipped.
pub fn import_annotations(
    store: &mut Store,
    format: Format,
    path: &Path,
    source: Option<Source>,
) -> Result<AnnotationImportReport> {
    let reviewed = matches!(source, None | Some(Source::Person));
    let imported = formats::read(format, path)?;
    let ds = imported.dataset;
    let mut rep = AnnotationImportReport {
        images: ds.images.len(),
        ..Default::default()
    };
    // Resolve images (reads files) before the transaction.
    let mut targets: Vec<(Option<i64>, Option<Image>)> = Vec::new();
    for (im, origin) in ds.images.iter().zip(&imported.origins) {
        match &im.path {
            Some(p) => {
                let data = std::fs::read(p).map_err(|e| Error::io(p, e))?;
                let sha = sha256_hex(&data);
                let frame = store
                    .images_by_sha256(&sha)?
                    .into_iter()
                    .find(|i| !i.topic.is_empty());
                if let Some(f) = frame {
                    rep.matched_frames += 1;
                    targets.push((Some(f.id), None));
                    continue;
                }
                let (w, h, fmt) = probe(&data, &|| p.display().to_string())?;
                targets.push((
                    None,
                    Some(Image {
                        id: 0,
                        log: canonical(p)?,
                        topic: String::new(),
                        log_time: 0,
                        sha256: sha,
                        width: w,
                        height: h,
                        bytes: data.len() as u64,
                        format: fmt,
                        reviewed: false,
                    }),
                ));
            }
            None => {
                rep.missing_image_files += 1;
                let dir = origin.parent().unwrap_or(Path::new("."));
                let fake = dir.join(&im.file);
                let lower = im.file.to_ascii_lowercase();
                let fmt = if lower.ends_with(".png") { "png" } else { "jpeg" };
                tracing::warn!(
                    "{}: image {} not found; its boxes are stored without pixels",
                    origin.display(),
                    im.file
                );
                targets.push((
                    None,
                    Some(Image {
                        id: 0,
                        log: fake.to_string_lossy().into_owned(),
                        topic: String::new(),
                        log_time: 0,
                        sha256: String::new(),
                        width: im.width,
                        height: im.height,
                        bytes: 0,
                        format: fmt.into(),
                        reviewed: false,
                    }),
                ));
            }
        }
    }
    let existing: HashMap<String, u32> = store.classes()?.into_iter().map(|(i, n)| (n, i)).collect();
    let mut class_ids: HashMap<String, u32> = HashMap::new();
    let mut used: HashSet<u32> = existing.values().copied().collect();
    for (i, l) in ds.labels.iter().enumerate() {
        let id = match existing.get(l) {
            Some(&c) => c,
            None => {
                let mut c = i as u32;
                while used.contains(&c) {
                    c += 1;
                }
                c
            }
        };
        used.insert(id);
        class_ids.insert(l.clone(), id);
    }
    store.batch(|tx| {
        for ((im, origin), (frame, new_image)) in ds.images.iter().zip(&imported.origins).zip(&targets) {
            let image_id = match (frame, new_image) {
                (Some(id), _) => *id,
                (None, Some(img)) => {
                    let (id, new) = tx.add_image(img)?;
                    rep.new_images += new as usize;
                    id
                }
                (None, None) => unreachable!("every image resolves to a frame or a new image"),
            };
            let origin_s = origin.to_string_lossy().into_owned();
            if tx.has_boxes_from_origin(image_id, &origin_s)? {
                rep.already_imported += 1;
                continue;
            }
            for b in &im.boxes {
                let nb = NewBox {
                    x: b.x,
                    y: b.y,
                    w: b.w,
                    h: b.h,
                    class_id: class_ids.get(&b.label).copied(),
                    class_name: b.label.clone(),
                    source: source.or(b.source).unwrap_or(Source::Person),
                    score: b.score.unwrap_or(1.0),
                    model_sha256: String::new(),
                    track_id: 0,
                    reviewed,
                    origin: origin_s.clone(),
                    occluded: b.occluded,
                    truncated: b.truncated,
                };
                tx.add_box(image_id, &nb, "import-annotations")
                    .map_err(|e| match e {
                        Error::Usage(m) => {
                            Error::invalid(origin, format!("image {} annotation id {}", im.file, b.id), m)
                        }
                        e => e,
                    })?;
                rep.boxes += 1;
            }
            if reviewed {
                tx.set_image_reviewed(image_id, true)?;
            }
        }
        Ok(())
    })?;
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::logs::{import_log, write_demo_log, DemoOptions, ImportFrom};

    fn reviewed_store(dir: &Path) -> Store {
        let log = dir.join("demo.mcap");
        write_demo_log(
            &log,
            &DemoOptions {
                frames: 6,
                ..Default::default()
            },
        )
        .unwrap();
        let mut s = Store::open(dir.join("s.db"), true).unwrap();
        import_log(
            &mut s,
            &log,
            ImportFrom::GroundTruth,
            vpd_msgs::topics::CAMERA_FRONT,
        )
        .unwrap();
        import_log(
            &mut s,
            &log,
            ImportFrom::Perception,
            vpd_msgs::topics::CAMERA_FRONT,
        )
        .unwrap();
        // Review: nudge one box by a fraction of a pixel and mark it occluded, mark another
        // truncated, accept 4 frames (which merges the model's boxes into the ground truth's).
        let imgs = s.images().unwrap();
        let b = s.boxes(imgs[0].id).unwrap()[0].clone();
        s.update_box(
            b.id,
            &crate::BoxPatch {
                x: Some(b.x + 0.37),
                w: Some(b.w + 0.25),
                occluded: Some(true),
                ..Default::default()
            },
            "t",
        )
        .unwrap();
        let b = s.boxes(imgs[1].id).unwrap()[0].clone();
        s.update_box(
            b.id,
            &crate::BoxPatch {
                truncated: Some(true),
                ..Default::default()
            },
            "t",
        )
        .unwrap();
        for im in &imgs[..4] {
            s.accept_image(im.id, "t").unwrap();
        }
        s
    }

    #[test]
    fn export_then_import_each_format_is_lossless() {
        for f in [Format::Coco, Format::Yolo, Format::Voc, Format::Cvat] {
            let dir = tempfile::tempdir().unwrap();
            let s = reviewed_store(dir.path());
            let want = s.box_set(BoxSet::Reviewed).unwrap();
            assert!(want.len() >= 4);
            assert!(want.iter().any(|b| b.occluded) && want.iter().any(|b| b.truncated));
            assert!(want.iter().any(|b| b.source == Source::GroundTruth));
            let out = dir.path().join(format!("out-{}", f.name()));
            let opt = ExportOptions {
                split: Split {
                    val_fraction: 0.25,
                    ..Default::default()
                },
                ..Default::default()
            };
            let r = export(&s, f, &out, &opt).unwrap();
            assert_eq!((r.images, r.boxes), (4, want.len()));
            let split = if f.has_subsets() { (3, 1) } else { (4, 0) };
            assert_eq!((r.train, r.val), split, "{f:?}");
            // Into a fresh store: images come back as files, matched by sha256.
            let mut t = Store::open(dir.path().join(format!("t-{}.db", f.name())), true).unwrap();
            let rep = import_annotations(&mut t, f, &out, None).unwrap();
            assert_eq!(
                (rep.images, rep.new_images, rep.boxes, rep.missing_image_files),
                (4, 4, want.len(), 0),
                "{f:?}"
            );
            let sha_of: HashMap<i64, String> = s
                .images()
                .unwrap()
                .into_iter()
                .map(|i| (i.id, i.sha256))
                .collect();
            let got = t.box_set(BoxSet::Reviewed).unwrap();
            let tsha: HashMap<i64, String> = t
                .images()
                .unwrap()
                .into_iter()
                .map(|i| (i.id, i.sha256))
                .collect();
            for w in &want {
                // Corners: exact in COCO and CVAT, whole pixels in VOC, 1e-6 of the size in YOLO.
                let tol = if matches!(f, Format::Coco | Format::Cvat) {
                    1e-9
                } else {
                    0.5
                };
                let m = got.iter().find(|g| {
                    tsha[&g.image_id] == sha_of[&w.image_id]
                        && g.class_name == w.class_name
                        && (g.x - w.x).abs() <= tol
                        && (g.y - w.y).abs() <= tol
                        && (g.x + g.w - w.x - w.w).abs() <= tol
                        && (g.y + g.h - w.y - w.h).abs() <= tol
                });
                let Some(g) = m else { panic!("{f:?}: {w:?} lost") };
                assert!(g.reviewed, "{f:?}");
                if f != Format::Yolo {
                    assert_eq!((g.occluded, g.truncated), (w.occluded, w.truncated), "{f:?}");
                }
                let source = if matches!(f, Format::Coco | Format::Cvat) {
                    w.source
                } else {
                    Source::Person
                };
                assert_eq!(g.source, source, "{f:?}");
                if f == Format::Coco && w.source == Source::Model {
                    assert_eq!(g.score, w.score);
                }
            }
            assert_eq!(labels(&t).unwrap(), labels(&s).unwrap(), "{f:?}: class ids kept");
            // Into the source store: boxes land on the log frames; a second import adds nothing.
            let mut s2 = Store::open(s.path(), false).unwrap();
            let n0 = s2.all_boxes().unwrap().len();
            let rep = import_annotations(&mut s2, f, &out, Some(Source::Person)).unwrap();
            assert_eq!(rep.matched_frames, 4);
            let rep2 = import_annotations(&mut s2, f, &out, Some(Source::Person)).unwrap();
            assert_eq!((rep2.boxes, rep2.already_imported), (0, 4));
            assert_eq!(s2.all_boxes().unwrap().len(), n0 + want.len());
        }
    }

    fn png(path: &Path, v: u8) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        image::RgbImage::from_pixel(8, 6, image::Rgb([v, v, v]))
            .save(path)
            .unwrap();
    }

    fn coco_set(dir: &Path, files: &[&str]) {
        let images: Vec<_> = files
            .iter()
            .enumerate()
            .map(|(i, f)| serde_json::json!({"id": i + 1, "file_name": f, "width": 8, "height": 6}))
            .collect();
        let anns: Vec<_> = (0..files.len())
            .map(|i| serde_json::json!({"id": i + 1, "image_id": i + 1, "category_id": 1, "bbox": [1, 1, 3, 2]}))
            .collect();
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(
            dir.join("annotations.json"),
            serde_json::to_vec(&serde_json::json!({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "car"}]}))
                .unwrap(),
        )
        .unwrap();
    }

    #[test]
    fn image_names_outside_the_import_folder_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        png(&d.join("secret.png"), 9);
        let secret = d.join("secret.png").display().to_string();
        let mut s = Store::open(d.join("s.db"), true).unwrap();
        for (k, name) in ["../secret.png", "images/../../secret.png", secret.as_str(), ""]
            .iter()
            .enumerate()
        {
            let set = d.join(format!("coco{k}"));
            png(&set.join("images/ok.png"), 1);
            coco_set(&set, &["ok.png", name]);
            let e = import_annotations(&mut s, Format::Coco, &set, None)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("image id 2") && e.contains("leaves the import folder"),
                "{e}"
            );
        }
        let voc = d.join("voc");
        std::fs::create_dir_all(voc.join("Annotations")).unwrap();
        std::fs::write(
            voc.join("Annotations/a.xml"),
            "<annotation>\n<filename>../../secret.png</filename><size><width>8</width><height>6</height></size>\n\
             <object><name>car</name><bndbox><xmin>1</xmin><ymin>1</ymin><xmax>3</xmax><ymax>3</ymax></bndbox></object></annotation>",
        )
        .unwrap();
        let e = import_annotations(&mut s, Format::Voc, &voc, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("a.xml") && e.contains("<filename> (line 2") && e.contains("../../secret.png"),
            "{e}"
        );
        for (name, subset) in [(secret.as_str(), ""), ("x.png", " subset=\"../..\"")] {
            let cvat = d.join("cvat");
            std::fs::create_dir_all(&cvat).unwrap();
            std::fs::write(
                cvat.join("annotations.xml"),
                format!(
                    "<annotations>\n<image id=\"0\" name=\"{name}\" width=\"8\" height=\"6\"{subset}>\
                         <box label=\"car\" xtl=\"1\" ytl=\"1\" xbr=\"3\" ybr=\"3\"/></image></annotations>"
                ),
            )
            .unwrap();
            let e = import_annotations(&mut s, Format::Cvat, &cvat, None)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("<image> 1 (line 2") && e.contains("leaves the import folder"),
                "{e}"
            );
        }
        // Nothing was stored by any of them.
        assert!(s.images().unwrap().is_empty());
        assert!(s.all_boxes().unwrap().is_empty());
    }

    #[test]
    fn only_the_imported_file_is_served() {
        let dir = tempfile::tempdir().unwrap();
        let set = dir.path().join("set");
        png(&set.join("images/a.png"), 1);
        coco_set(&set, &["a.png", "missing.png"]);
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        let r = import_annotations(&mut s, Format::Coco, &set, None).unwrap();
        assert_eq!((r.new_images, r.missing_image_files), (2, 1));
        let imgs = s.images().unwrap();
        let (a, missing) = (&imgs[0], &imgs[1]);
        let mut src = ImageSource::new();
        assert_eq!(
            src.bytes(a).unwrap().0,
            std::fs::read(set.join("images/a.png")).unwrap()
        );
        // Another file put where the imported one was, or where a missing one would have been.
        png(&set.join("images/a.png"), 200);
        let e = src.bytes(a).unwrap_err().to_string();
        assert!(e.contains("changed since it was imported"), "{e}");
        let e = src.bytes(missing).unwrap_err().to_string();
        assert!(e.contains("missing.png"), "{e}");
        png(Path::new(&missing.log), 3);
        let e = src.bytes(missing).unwrap_err().to_string();
        assert!(e.contains("imported without its file"), "{e}");
    }

    #[test]
    fn export_refuses_a_non_empty_folder_and_replaces_with_force() {
        let dir = tempfile::tempdir().unwrap();
        let s = reviewed_store(dir.path());
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        std::fs::write(out.join("keep.txt"), "x").unwrap();
        assert!(export(&s, Format::Coco, &out, &ExportOptions::default())
            .unwrap_err()
            .to_string()
            .contains("--force"));
        assert!(out.join("keep.txt").exists());
        let opt = ExportOptions {
            predictions: Some(BoxSet::Source(Source::Model)),
            force: true,
            ..Default::default()
        };
        export(&s, Format::Coco, &out, &opt).unwrap();
        assert!(!out.join("keep.txt").exists());
        for f in [
            "annotations/instances_train.json",
            "annotations/instances_val.json",
            "predictions_train.json",
            "predictions_val.json",
        ] {
            assert!(out.join(f).is_file(), "{f}");
        }
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
            .collect();
        assert!(leftovers.is_empty());
    }

    #[test]
    fn accepted_frames_export_one_box_per_object() {
        let dir = tempfile::tempdir().unwrap();
        let s = reviewed_store(dir.path());
        let out = dir.path().join("coco");
        export(&s, Format::Coco, &out, &ExportOptions::default()).unwrap();
        let back = formats::read(Format::Coco, &out).unwrap().dataset;
        let mut n = 0;
        for im in &back.images {
            for (i, a) in im.boxes.iter().enumerate() {
                n += 1;
                for b in &im.boxes[i + 1..] {
                    let iou = crate::store::iou_xywh([a.x, a.y, a.w, a.h], [b.x, b.y, b.w, b.h]);
                    assert!(a.label != b.label || iou <= 0.5, "{a:?} {b:?}");
                }
            }
        }
        // The demo's model finds most cars the ground truth has: merged, not exported twice.
        let merged = s
            .all_boxes()
            .unwrap()
            .iter()
            .filter(|b| b.merged_into.is_some())
            .count();
        assert!(merged > 0 && n == s.box_set(BoxSet::Reviewed).unwrap().len());
    }

    #[test]
    fn two_logs_of_one_name_export_every_frame() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Store::open(dir.path().join("s.db"), true).unwrap();
        for run in ["run1", "run2"] {
            let d = dir.path().join(run);
            std::fs::create_dir(&d).unwrap();
            let log = d.join("log.mcap");
            // Different seeds: different pixels at the same log times.
            let seed = if run == "run1" { 1 } else { 2 };
            write_demo_log(
                &log,
                &DemoOptions {
                    frames: 3,
                    seed,
                    ..Default::default()
                },
            )
            .unwrap();
            import_log(
                &mut s,
                &log,
                ImportFrom::GroundTruth,
                vpd_msgs::topics::CAMERA_FRONT,
            )
            .unwrap();
        }
        let out = dir.path().join("yolo");
        let opt = ExportOptions {
            boxes: BoxSet::Active,
            split: Split {
                val_fraction: 0.0,
                ..Default::default()
            },
            ..Default::default()
        };
        let r = export(&s, Format::Yolo, &out, &opt).unwrap();
        assert_eq!(r.images, 6);
        let files = std::fs::read_dir(out.join("images/train")).unwrap().count();
        let labels = std::fs::read_dir(out.join("labels/train")).unwrap().count();
        assert_eq!((files, labels), (6, 6));
        let mut t = Store::open(dir.path().join("t.db"), true).unwrap();
        let rep = import_annotations(&mut t, Format::Yolo, &out, None).unwrap();
        assert_eq!((rep.images, rep.new_images, rep.boxes), (6, 6, r.boxes));
    }

    #[test]
    fn split_is_seeded_stable_and_keeps_logs_together() {
        let img = |log: &str, t: u64| Image {
            id: t as i64,
            log: format!("/data/{log}.mcap"),
            topic: "/camera/front".into(),
            log_time: t,
            sha256: sha256_hex(format!("{log}{t}").as_bytes()),
            width: 8,
            height: 8,
            bytes: 1,
            format: "png".into(),
            reviewed: true,
        };
        let imgs: Vec<Image> = (0..100)
            .map(|t| img(["a", "b", "c", "d", "e"][t as usize % 5], t))
            .collect();
        let by_frame = |seed| Split {
            val_fraction: 0.2,
            by: SplitBy::Frame,
            seed,
        };
        let v = split_images(&imgs, &by_frame(1)).unwrap();
        assert_eq!(v.iter().filter(|x| **x).count(), 20);
        assert_eq!(
            v,
            split_images(&imgs, &by_frame(1)).unwrap(),
            "same seed, same split"
        );
        assert_ne!(v, split_images(&imgs, &by_frame(2)).unwrap());
        // A frame keeps its subset when frames are added.
        let more: Vec<Image> = imgs
            .iter()
            .cloned()
            .chain((100..110).map(|t| img("f", t)))
            .collect();
        let v2 = split_images(&more, &by_frame(1)).unwrap();
        let moved = v.iter().zip(&v2).filter(|(a, b)| a != b).count();
        assert!(moved <= 3, "{moved} frames changed subset");
        let by_log = Split {
            by: SplitBy::Log,
            ..by_frame(1)
        };
        let v = split_images(&imgs, &by_log).unwrap();
        assert_eq!(v.iter().filter(|x| **x).count(), 20, "one log of five");
        for l in ["a", "b", "c", "d", "e"] {
            let sub: Vec<bool> = imgs
                .iter()
                .zip(&v)
                .filter(|(i, _)| i.log.ends_with(&format!("/{l}.mcap")))
                .map(|(_, v)| *v)
                .collect();
            assert!(sub.iter().all(|x| *x == sub[0]), "log {l} is split");
        }
        assert!(split_images(
            &imgs,
            &Split {
                val_fraction: 1.5,
                ..by_log
            }
        )
        .is_err());
        assert!(split_images(
            &imgs,
            &Split {
                val_fraction: 0.0,
                ..by_log
            }
        )
        .unwrap()
        .iter()
        .all(|v| !v));
    }
}
