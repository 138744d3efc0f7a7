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

fn to_dataset(
    store: &Store,
    images: &[Image],
    boxes: &[LabelBox],
    labels: &[String],
    with_data: bool,
    scores: bool,
) -> Result<Dataset> {
    let mut by_image: HashMap<i64, Vec<&LabelBox>> = HashMap::new();
    for b in boxes {
        by_image.entry(b.image_id).or_default().push(b);
    }
    let mut src = ImageSource::new();
    let mut ds = Dataset {
        labels: labels.to_vec(),
        images: Vec::new(),
    };
    for im in images {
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
            file: export_name(im),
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
                            score: scores.then_some(b.score),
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

/// Writes each image's encoded bytes to `folder`/[`export_name`], reading every log once.
fn write_image_files(images: &[Image], folder: &Path) -> Result<()> {
    std::fs::create_dir_all(folder).map_err(|e| Error::io(folder, e))?;
    let mut by_log: BTreeMap<(&str, &str), HashMap<u64, String>> = BTreeMap::new();
    for im in images {
        if im.topic.is_empty() {
            let target = folder.join(export_name(im));
            std::fs::copy(&im.log, &target).map_err(|e| Error::io(&im.log, e))?;
        } else {
            by_log
                .entry((im.log.as_str(), im.topic.as_str()))
                .or_default()
                .insert(im.log_time, export_name(im));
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
                    if let Some(name) = want.get(&t) {
                        let p = folder.join(name);
                        match std::fs::write(&p, &m.data) {
                            Ok(()) => found += 1,
                            Err(e) => err = Some(Error::io(p, e)),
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
}

/// Writes `set` in `format` to the folder `out`, with the images beside the labels. The folder is
/// built beside `out` and renamed into place; an existing non-empty `out` is replaced only with
/// `force`. `predictions` (COCO only) adds predictions.json, a results file of that set.
pub fn export(
    store: &Store,
    format: Format,
    out: &Path,
    set: BoxSet,
    predictions: Option<BoxSet>,
    force: bool,
) -> Result<ExportReport> {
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
    // Images are written after the labels, one pass per log, not kept in memory.
    let ds = to_dataset(store, &images, &boxes, &labels, false, false)?;
    let pred = match predictions {
        Some(p) => {
            let pb: Vec<LabelBox> = store
                .box_set(p)?
                .into_iter()
                .filter(|b| keep.contains(&b.image_id))
                .collect();
            Some((pb.len(), to_dataset(store, &images, &pb, &labels, false, true)?))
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
    let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let written = formats::write(format, &ds, &tmp, pred.as_ref().map(|p| &p.1))
        .and_then(|_| write_image_files(&images, &tmp.join(format.image_folder())));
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

/// Imports annotations in `format` from `path` into the store, as boxes of `source` (a person's
/// are marked reviewed). An image whose file has the sha256 of a stored log frame is that frame;
/// any other becomes a file image.
pub fn import_annotations(
    store: &mut Store,
    format: Format,
    path: &Path,
    source: Source,
) -> Result<AnnotationImportReport> {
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
            if tx.has_boxes_from(image_id, source, &origin_s)? {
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
                    source,
                    score: b.score.unwrap_or(1.0),
                    model_sha256: String::new(),
                    track_id: 0,
                    reviewed: source == Source::Person,
                    origin: origin_s.clone(),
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
            if source == Source::Person {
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
        // Review: accept ground truth on 4 frames, nudge one box by a fraction of a pixel.
        let imgs = s.images().unwrap();
        for im in &imgs[..4] {
            for b in s.boxes(im.id).unwrap() {
                if b.source == Source::Model {
                    s.delete_box(b.id, "t").unwrap();
                }
            }
            s.accept_image(im.id, "t").unwrap();
        }
        let b = s.boxes(imgs[0].id).unwrap()[0].clone();
        s.update_box(
            b.id,
            &crate::BoxPatch {
                x: Some(b.x + 0.37),
                w: Some(b.w + 0.25),
                ..Default::default()
            },
            "t",
        )
        .unwrap();
        s
    }

    #[test]
    fn export_then_import_each_format_is_lossless() {
        for f in [Format::Coco, Format::Yolo, Format::Voc, Format::Cvat] {
            let dir = tempfile::tempdir().unwrap();
            let s = reviewed_store(dir.path());
            let want = s.box_set(BoxSet::Reviewed).unwrap();
            assert!(want.len() >= 4);
            let out = dir.path().join(format!("out-{}", f.name()));
            let r = export(&s, f, &out, BoxSet::Reviewed, None, false).unwrap();
            assert_eq!((r.images, r.boxes), (4, want.len()));
            // Into a fresh store: images come back as files, matched by sha256.
            let mut t = Store::open(dir.path().join(format!("t-{}.db", f.name())), true).unwrap();
            let rep = import_annotations(&mut t, f, &out, Source::Person).unwrap();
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
                let m = got.iter().find(|g| {
                    tsha[&g.image_id] == sha_of[&w.image_id]
                        && g.class_name == w.class_name
                        && (g.x - w.x).abs() <= 0.5
                        && (g.y - w.y).abs() <= 0.5
                        && (g.w - w.w).abs() <= 0.5
                        && (g.h - w.h).abs() <= 0.5
                });
                assert!(m.is_some(), "{f:?}: {w:?} lost");
            }
            assert_eq!(labels(&t).unwrap(), labels(&s).unwrap(), "{f:?}: class ids kept");
            // Into the source store: boxes land on the log frames; a second import adds nothing.
            let mut s2 = Store::open(s.path(), false).unwrap();
            let n0 = s2.all_boxes().unwrap().len();
            let rep = import_annotations(&mut s2, f, &out, Source::Person).unwrap();
            assert_eq!(rep.matched_frames, 4);
            let rep2 = import_annotations(&mut s2, f, &out, Source::Person).unwrap();
            assert_eq!((rep2.boxes, rep2.already_imported), (0, 4));
            assert_eq!(s2.all_boxes().unwrap().len(), n0 + want.len());
        }
    }

    #[test]
    fn export_refuses_a_non_empty_folder_and_replaces_with_force() {
        let dir = tempfile::tempdir().unwrap();
        let s = reviewed_store(dir.path());
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        std::fs::write(out.join("keep.txt"), "x").unwrap();
        assert!(export(&s, Format::Coco, &out, BoxSet::Reviewed, None, false)
            .unwrap_err()
            .to_string()
            .contains("--force"));
        assert!(out.join("keep.txt").exists());
        export(
            &s,
            Format::Coco,
            &out,
            BoxSet::Reviewed,
            Some(BoxSet::Source(Source::Model)),
            true,
        )
        .unwrap();
        assert!(!out.join("keep.txt").exists());
        assert!(out.join("annotations.json").exists() && out.join("predictions.json").exists());
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
            .collect();
        assert!(leftovers.is_empty());
    }
}
